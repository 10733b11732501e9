"""What the TCA policy reads, built by the same functions from a recorded LH demo (offline, for BC and the demo
loss) and from the live env (online, for DA-PPO and evaluation):

- VA frame (F,): every task body's pose (a sphere's without its orientation: `SYMMETRIC_SHAPES`), the episode
  time t / horizon, and per arm a phase clock (steps since its current plan step became active); with
  ``robot_state`` also the robot's 44 joint positions and velocities, each hand's grasp-site pose by forward
  kinematics and each body's position relative to each hand. The robot state is off by default: the policy's
  action is an absolute hand target, and a cloned policy that sees where its hand is learns to copy it
  ("target = here"), so its hands stall (measured in the README). With ``release_rows`` each arm's hand
  closure while the arm is on a release into a tray or a drawer, zeros otherwise; with ``push_rows`` the frame
  ends with each arm's grasp-site position while the arm is on a push, zeros otherwise (`VAFeatures`).
- LH_plan tokens (S, P): per plan step the Sentence-BERT embedding of its language ("grasp the apple with the
  left hand"), the arm, the PA, as one-hots.
- plan progress (S, 3): R_LLM(o_t) per step (`RewardLLM.progress`: done, active, shaped term).
- LH_demo tokens (K, D): K keyframes of one reference demo: its VA frame (normalised), its fraction of steps
  done and its time; with R_LLM(s_t) at those keyframes beside them.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence

import numpy as np

from maptca.data.pa_specs import pa_language
from maptca.planner.schema import PlannerReply
from maptca.sim.ik import ArmIK
from maptca.sim.objects import CATALOGUE
from maptca.sim.predicates import PA_NAMES
from maptca.sim.robot import ARMS, arm_slice, hand_closure, hand_slice
from maptca.sim.scene import compile_scene
from maptca.sim.targets import MOVABLE_CONTAINERS

SLOTS = ("obj_a", "obj_b")
QVEL_SCALE = 0.1   # joint velocities are an order of magnitude larger than positions

# Shapes whose orientation the VA frame leaves out (a constant identity quaternion in its place): nothing the
# task or a grasp depends on turns with a sphere, while a fruit rolling in the bowl turns it arbitrarily. A
# released apple lay rolled over in the bowl at 11 of the demos' stds from their mean quaternion, and the cloned
# policy's second arm, reacting to it, almost never reached the bowl (README: BC on lh1, mean of three seeds,
# 0.56 -> 0.62; lh4, whose peach is a sphere, 0.42 -> 0.55). A box's or a pear's heading decides its grasp.
SYMMETRIC_SHAPES = ("sphere",)
IDENTITY_QUAT = np.array([1.0, 0.0, 0.0, 0.0])


def unoriented_bodies(bodies: Sequence[str], objects: Sequence[str]) -> tuple[int, ...]:
    """Indices into `bodies` (the scene's task bodies, observation order) of the slot objects whose shape is in
    SYMMETRIC_SHAPES; `objects`: the catalogue objects in slot order."""
    names = dict(zip(SLOTS, objects))
    return tuple(i for i, b in enumerate(bodies)
                 if b in names and names[b] in CATALOGUE and CATALOGUE[names[b]].shape in SYMMETRIC_SHAPES)


CLOCK_SCALE = 100.0   # steps: a phase clock of 1.0 is 4 s into a plan step


def arm_rows(step_arms: Sequence[str]) -> dict[str, list[int]]:
    """Per arm, the plan rows of its steps, in plan order."""
    return {arm: [i for i, a in enumerate(step_arms) if a == arm] for arm in ARMS}


def active_row(progress: np.ndarray, rows: Sequence[int]) -> int | None:
    """The arm's active plan row in one frame's progress (S, 3): the first of `rows` flagged active, or None (the
    arm is waiting on the other arm or has finished)."""
    return next((i for i in rows if progress[i, 1] > 0.5), None)


class PhaseClock:
    """Per arm, the steps since its active plan step changed; fed one progress array (S, 3) per frame, in order."""

    def __init__(self, step_arms: Sequence[str]):
        self.rows = arm_rows(step_arms)
        self.reset()

    def reset(self) -> None:
        self.active: dict[str, int | None] = {arm: None for arm in ARMS}
        self.since = {arm: 0 for arm in ARMS}

    def update(self, progress: np.ndarray) -> np.ndarray:
        out = np.zeros(len(ARMS), np.float32)
        for k, arm in enumerate(ARMS):
            idx = active_row(progress, self.rows[arm])
            if idx is not None and idx != self.active[arm]:
                self.active[arm], self.since[arm] = idx, 0
            else:
                self.since[arm] += 1
            out[k] = self.since[arm] / CLOCK_SCALE
        return out


class VAFeatures:
    """VA frame features of one scene (task and its observed bodies)."""

    def __init__(self, task: str, n_bodies: int, horizon: int, robot_state: bool = False,
                 unoriented: Sequence[int] = (), push_rows: Sequence[Sequence[int]] | None = None,
                 hidden: Mapping[int, Sequence[int]] | None = None,
                 release_rows: Sequence[Sequence[int]] | None = None):
        """`unoriented`: indices of the bodies whose orientation is left out (`unoriented_bodies`).
        `release_rows`: per arm (`ARMS` order), the plan rows of its gentle releases (`gentle_release_rows`);
        given, the frame holds each arm's hand closure (`hand_closure`) while one of them is active, zeros
        otherwise. Why: the demos' release into a tray or a drawer opens the hand to 2/3 at the bottom, then rises
        with the object still in it and only then opens fully (`ScriptedOperator._let_go`); the objects barely
        move while the hand opens, so without the hand's closure the frames before and after the opening look
        alike, and the cloned hand opened part-way, closed again and held on (docs/experiments.md, "lh4's second
        release"). The signal is small where the fingers wrap the object (lh4's demos: 0.74-0.81 held, 0.82
        opened to 2/3, about 0.3 fully open); a non-zero entry also says that the arm is on such a release.
        `push_rows`: per arm (`ARMS` order), the plan rows of its pushes (`push_rows`); given, the frame ends with
        each arm's grasp-site position (6,) while one of them is active, zeros otherwise. Why: a push is a path
        through phases the objects do not show (over the handle, down behind it, through it); without its hand
        the policy can tell them apart only by the clock, and it pushes half-way and drags the drawer back (README).
        Only while pushing, as the hand elsewhere teaches "target = here" (`robot_state`).
        `hidden`: plan row -> bodies (indices) whose poses the frame hides (NaN: not observed) while that row is
        active: a free push's `pushed_bodies`. Why: the demos' push targets run a centimetre ahead of the drawer
        they drive, so a policy that sees the drawer learns "target = drawer + a little", and its target follows
        the drawer back and forth (a closed loop that leaves it half open); hidden, and with one demo's path to
        follow (`align_pushes`), it closed lh2's drawer in 8 of the 15 test scenes that reached the push, but both
        pushing tasks' averages fell (opt-in, `TCAConfig.hide_pushed`; docs/experiments.md). NaN rather than a
        stand-in pose, so that the demos' statistics are those of the visible frames (`build_context`) and the
        policy reads a hidden entry as their mean (`TCAPolicy`): with the origin written instead, lh2's push (a
        quarter of its frames) set an item's height std from 6 to 35 cm, so every other step saw the objects at a
        sixth of the resolution. The frame then ends with one flag per such row (1 while it hides), as a pose read
        as the mean no longer says it is hidden."""
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1 step; got {horizon}")
        if any(not 0 <= b < n_bodies for b in unoriented):
            raise ValueError(f"unoriented bodies must be in [0, {n_bodies}); got {list(unoriented)}")
        self.robot_state = robot_state
        quat = np.zeros((n_bodies, 7), bool)
        quat[list(unoriented), 3:] = True
        self._fixed = quat.reshape(-1)   # env_state entries replaced by the identity quaternion
        self._any_fixed = bool(self._fixed.any())
        self._fixed_value = np.tile(np.concatenate([np.zeros(3), IDENTITY_QUAT]), n_bodies)
        if push_rows is not None and len(push_rows) != len(ARMS):
            raise ValueError(f"push_rows must hold one list of plan rows per arm ({len(ARMS)}); got {push_rows!r}")
        self.push_rows = None if push_rows is None else [frozenset(r) for r in push_rows]
        if release_rows is not None and len(release_rows) != len(ARMS):
            raise ValueError(f"release_rows must hold one list of plan rows per arm ({len(ARMS)}); got "
                             f"{release_rows!r}")
        self.release_rows = None if release_rows is None else [frozenset(r) for r in release_rows]
        self.hidden = {int(i): sorted(set(b)) for i, b in (hidden or {}).items() if len(b)}
        if any(not 0 <= b < n_bodies for bs in self.hidden.values() for b in bs):
            raise ValueError(f"hidden bodies must be in [0, {n_bodies}); got {dict(hidden)!r}")
        self.task = task
        self.n_bodies, self.horizon = n_bodies, horizon
        self.dim = (7 * n_bodies + 1 + len(ARMS) + (88 + 2 * 9 + 2 * 3 * n_bodies if robot_state else 0)
                    + (len(ARMS) if release_rows is not None else 0)
                    + (3 * len(ARMS) if push_rows is not None else 0) + len(self.hidden))

    def physical_mask(self) -> np.ndarray:
        """(F,) 1 for measured physical features (poses, joints), 0 for the time, the phase clocks and the hidden
        flags: BC's input noise models sensing and tracking error, not a wrong clock."""
        m = np.ones(self.dim, np.float32)
        m[7 * self.n_bodies:7 * self.n_bodies + 1 + len(ARMS)] = 0.0
        m[self.dim - len(self.hidden):] = 0.0
        return m

    def frame(self, state: np.ndarray, env_state: np.ndarray, t: int, clock: np.ndarray,
              progress: np.ndarray | None = None) -> np.ndarray:
        """(F,) from state (88,) = qpos, qvel of the robot, env_state (7 n,) = body poses, step t, the phase
        clock (2,) and, with `release_rows`, `push_rows` or `hidden`, the plan progress (S, 3) that says which step
        each arm is on."""
        if self._any_fixed:
            env_state = np.where(self._fixed, self._fixed_value, env_state)
        if self.hidden:
            if progress is None:
                raise ValueError("VAFeatures.frame: progress is required with hidden bodies")
            hiding = [float(progress[i, 1] > 0.5) for i in self.hidden]   # the rows' flags, the frame's last
            hide = [b for on, bs in zip(hiding, self.hidden.values()) if on for b in bs]
            if hide:
                env_state = np.array(env_state, np.float64).reshape(self.n_bodies, 7)
                env_state[hide] = np.nan
                env_state = env_state.reshape(-1)
        parts = [env_state, [t / self.horizon], clock]
        if self.robot_state:
            hands, rel = [], []
            body_pos = env_state.reshape(self.n_bodies, 7)[:, :3]
            for arm in ARMS:
                p, R = self.fk[arm].forward(state[arm_slice(arm)])
                hands += [p, R[:, 0], R[:, 2]]
                rel.append((body_pos - p).reshape(-1))
            parts += [state[:44], QVEL_SCALE * state[44:], *hands, *rel]
        if self.release_rows is not None:
            if progress is None:
                raise ValueError("VAFeatures.frame: progress is required with release_rows")
            parts.append([hand_closure(state[hand_slice(arm)]) if any(progress[i, 1] > 0.5 for i in rows) else 0.0
                          for arm, rows in zip(ARMS, self.release_rows)])
        if self.push_rows is not None:
            if progress is None:
                raise ValueError("VAFeatures.frame: progress is required with push_rows")
            for arm, rows in zip(ARMS, self.push_rows):
                pushing = any(progress[i, 1] > 0.5 for i in rows)
                parts.append(self.fk[arm].forward(state[arm_slice(arm)])[0] if pushing else np.zeros(3))
        if self.hidden:
            parts.append(hiding)
        return np.concatenate(parts).astype(np.float32)

    @functools.cached_property
    def fk(self) -> dict[str, ArmIK]:
        """Per arm, forward kinematics of the task's scene (compiled on first use: only the robot state, the
        pushing hands and `hand_positions` need it)."""
        model = compile_scene(self.task)
        return {arm: ArmIK(model, arm) for arm in ARMS}

    def hand_positions(self, states: np.ndarray) -> np.ndarray:
        """(T, len(ARMS), 3) each arm's grasp-site position in the world for robot states (T, >= 44)."""
        return np.array([[self.fk[arm].forward(q[arm_slice(arm)])[0] for arm in ARMS] for q in states])

    def frames(self, states: np.ndarray, env_states: np.ndarray, progress: np.ndarray,
               step_arms: Sequence[str]) -> np.ndarray:
        """(T, F) for one episode's frames (step t = row index; progress (T, S, 3))."""
        clock = PhaseClock(step_arms)
        return np.stack([self.frame(s, e, t, clock.update(p), p)
                         for t, (s, e, p) in enumerate(zip(states, env_states, progress))])


def free_push(steps: Sequence, i: int) -> bool:
    """Whether plan step i (of the env's `PAStep`s) pushes a body its arm has not grasped (a drawer, a tray; not a
    cup slid along in the hand, which goes where the hand goes)."""
    s = steps[i]
    return s.pa == "push" and not any(p.arm == s.arm and p.pa == "grasp" and p.body == s.body for p in steps[:i])


def pushing_hand(frame: np.ndarray, arm: int) -> np.ndarray:
    """Arm `arm`'s (`ARMS` index) hand position in VA frames (..., F) built with `push_rows`: their last
    3 x len(ARMS) entries, zeros while the arm is not pushing."""
    start = frame.shape[-1] - 3 * len(ARMS) + 3 * arm
    return frame[..., start:start + 3]


def release_containers(field: str, value) -> tuple[str, ...]:
    """`value` (a list of container names, or a switch as the options were before they named containers: True
    for all of them, False or None for none) as a tuple of distinct `MOVABLE_CONTAINERS`, in that order; a
    ValueError naming `field` and the bad value otherwise."""
    if value is True or value is False or value is None:
        return MOVABLE_CONTAINERS if value else ()
    if isinstance(value, str) or not isinstance(value, (list, tuple)):
        raise ValueError(f"{field} must be a list of containers from {list(MOVABLE_CONTAINERS)}; got {value!r}")
    if any(v not in MOVABLE_CONTAINERS for v in value) or len(set(value)) < len(value):
        raise ValueError(f"{field} must name containers from {list(MOVABLE_CONTAINERS)}, each once; got "
                         f"{list(value)!r}")
    return tuple(c for c in MOVABLE_CONTAINERS if c in value)


def gentle_release_rows(steps: Sequence, containers: Sequence[str] = MOVABLE_CONTAINERS) -> list[list[int]]:
    """Per arm (`ARMS` order), the plan rows of its releases into a container that slides (`MOVABLE_CONTAINERS`:
    a tray, a drawer; only those of `containers`), which the demos let go of in phases (`steps`: the env's
    `PAStep`s). A release into a bowl opens the hand where it is: nothing for the closure to tell apart."""
    inside = set(containers) & set(MOVABLE_CONTAINERS)
    return [[i for i, s in enumerate(steps) if s.arm == arm and s.pa == "release" and s.target in inside]
            for arm in ARMS]


def push_rows(steps: Sequence) -> list[list[int]]:
    """Per arm (`ARMS` order), the plan rows of its pushes, free (`free_push`) or of an object it carries
    (`steps`: the env's `PAStep`s): where the VA frame shows the pushing hand (`push_hands`) and the push expert
    drives (`maptca.train.push_expert`)."""
    return [[i for i, s in enumerate(steps) if s.arm == arm and s.pa == "push"] for arm in ARMS]


def free_push_rows(steps: Sequence) -> list[int]:
    """The plan rows of the free pushes (`free_push`): what `pushed_bodies` hides and `align_pushes` aligns."""
    return [i for i in range(len(steps)) if free_push(steps, i)]


def carried_push_rows(steps: Sequence) -> list[int]:
    """The plan rows of the pushes that are not `free_push`: of an object the arm carries (lh3's cup)."""
    return [i for i, s in enumerate(steps) if s.pa == "push" and not free_push(steps, i)]


def push_expert_ignored(steps: Sequence, bodies: Sequence[str]) -> tuple[int, ...]:
    """The VA features (of frames laid out by `VAFeatures`, `bodies` its body names) the push expert does not read
    (`TCAConfig.va_ignored`): the time and the phase clocks, every body's orientation, and the pose of each body
    no push of the plan moves (`pushed_bodies`; a carried push moves the object in the hand). Why: a push's labels
    (`PushStroke`, `CarryStroke`) depend on where the hand and the pushed body are and on nothing else, and what
    the stage's candidate hands the expert differs from the demos in exactly these. On lh3 the cup sat in the hand
    turned 2-5 of the demos' stds (1-2 degrees each) past their range at the push's start, the kettle stayed
    tilted, the push began at other times; an expert that read them pushed the cup in 1 of 100 validation
    episodes, and one that does not in 56 (docs/experiments.md, "lh3's cup push: the push expert")."""
    index = {b: k for k, b in enumerate(bodies)}
    moved = {b for rows in pushed_bodies(steps, bodies).values() for b in rows}
    moved |= {index[steps[i].body] for i in carried_push_rows(steps) if steps[i].body in index}
    n = len(bodies)
    poses = [7 * b + k for b in range(n) for k in range(7) if k >= 3 or b not in moved]
    return tuple(poses + list(range(7 * n, 7 * n + 1 + len(ARMS))))   # then the time and each arm's clock


def pushed_bodies(steps: Sequence, bodies: Sequence[str]) -> dict[int, list[int]]:
    """Per free push of the plan (row; `steps`: the env's `PAStep`s), the indices into `bodies` (the VA's body
    names) of what moves with it: the pushed body and every body the plan released into or onto it (the drawer
    and the items in it, the tray and its fruit)."""
    index = {b: k for k, b in enumerate(bodies)}
    out = {}
    for i, s in enumerate(steps):
        if not free_push(steps, i):
            continue
        riding = {p.body for p in steps[:i] if p.pa == "release" and p.target == s.body}
        out[i] = sorted(index[b] for b in riding | {s.body} if b in index)
    return out


def step_language(reply: PlannerReply, objects: Sequence[str]) -> list[str]:
    """Each plan step as the DPA's language task, with the scene's object names in the slots."""
    names = dict(zip(SLOTS, objects))
    return [pa_language(s.pa, s.arm, names.get(s.object, s.object), s.target) for s in reply.steps]


def plan_token_dim(embedding_dim: int) -> int:
    return embedding_dim + len(ARMS) + len(PA_NAMES)


def plan_tokens(reply: PlannerReply, step_embeddings: np.ndarray) -> np.ndarray:
    """(S, P): the step text embeddings (S, E) with arm and PA one-hots."""
    if len(step_embeddings) != len(reply.steps):
        raise ValueError(f"need one embedding per plan step ({len(reply.steps)}); got {len(step_embeddings)}")
    onehots = np.zeros((len(reply.steps), len(ARMS) + len(PA_NAMES)), np.float32)
    for i, s in enumerate(reply.steps):
        onehots[i, ARMS.index(s.arm)] = 1.0
        onehots[i, len(ARMS) + PA_NAMES.index(s.pa)] = 1.0
    return np.concatenate([np.asarray(step_embeddings, np.float32), onehots], axis=1)


def pad_progress(progress: np.ndarray, max_plan_steps: int) -> np.ndarray:
    """(..., S, 3) -> (..., max_plan_steps, 3), zero rows past the plan."""
    S = progress.shape[-2]
    if S > max_plan_steps:
        raise ValueError(f"the plan has {S} steps, more than max_plan_steps={max_plan_steps}")
    # zeros and a slice rather than np.pad: this runs on every env step, and np.pad's set-up costs more than the copy
    out = np.zeros(progress.shape[:-2] + (max_plan_steps, progress.shape[-1]), np.float32)
    out[..., :S, :] = progress
    return out


def demo_tokens(va_normalised: np.ndarray, reward_now: np.ndarray, progress: np.ndarray, k: int
                ) -> tuple[np.ndarray, np.ndarray]:
    """K keyframes of one demo: tokens (K, F + 2) = [VA, fraction of steps done, time fraction], and R_LLM(s_t) (K,)."""
    T = len(va_normalised)
    idx = np.linspace(0, T - 1, k).round().astype(int)
    done = progress[idx, :, 0].mean(axis=1, keepdims=True)
    time = (idx / max(T - 1, 1))[:, None]
    return (np.concatenate([va_normalised[idx], done, time], axis=1).astype(np.float32),
            np.asarray(reward_now, np.float32)[idx])


def windows(frames: np.ndarray, window: int) -> np.ndarray:
    """(T, F) -> (T, W, F): row t holds frames t-W+1 .. t, the episode's first frame repeated before its start."""
    idx = np.arange(len(frames))[:, None] + np.arange(-window + 1, 1)[None]
    return frames[np.clip(idx, 0, None)]


class WindowBuffer:
    """The last W VA frames of each of N envs, for acting online (same padding as `windows`)."""

    def __init__(self, first: np.ndarray, window: int):
        self.buf = np.repeat(np.asarray(first, np.float32)[:, None], window, axis=1)   # (N, W, F)

    def push(self, frames: np.ndarray, reset: np.ndarray) -> np.ndarray:
        """Appends frames (N, F); envs with reset[i] start over from frames[i]. Returns the windows (N, W, F)."""
        self.buf = np.roll(self.buf, -1, axis=1)
        self.buf[:, -1] = frames
        if np.any(reset):
            self.buf[reset] = frames[reset][:, None]
        return self.buf

    def peek_with(self, i: int, frame: np.ndarray) -> np.ndarray:
        """Env i's window as it would be with `frame` appended (W, F), without changing the buffer."""
        return np.concatenate([self.buf[i, 1:], np.asarray(frame, np.float32)[None]], axis=0)
