"""Success predicates of the eight primitive actions (Table I), per arm and object/target.

These are the ground truth of every success table the project reports, so they are strict: a grasp is the
object held by the thumb and at least one finger *and* lifted with the hand, not a touch; a tilt is the
kettle held, tilted past the pour angle, with its spout over the cup.
"""

from __future__ import annotations

import mujoco
import numpy as np

from maptca.sim.geometry import tilt_of
from maptca.sim.handles import SceneHandles
from maptca.sim.targets import region

GRASP_RISE = 0.02       # m: a grasp has lifted the object at least this much
LIFT_HEIGHT = 0.08      # m above its resting height
MOVE_MARGIN = 0.02      # m: a moved object is over its target region, this far inside its edge
REST_SPEED = 0.05       # m/s: released objects have settled
HOLD_SPEED = 0.03       # m/s: a held object is steady
POUR_ANGLE = np.deg2rad(40)
SPOUT_TOL = 0.045       # m, horizontal, spout tip to cup mouth
DRAWER_CLOSED = 0.01    # m of slide travel
DRAWER_OPEN = 0.10
UPRIGHT = 0.35          # rad


class Predicates:
    """Evaluates PA success on one (model, data). Call `refresh()` after stepping, then any predicate."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, handles: SceneHandles):
        self.model, self.data, self.h = model, data, handles
        self.rest_z: dict[str, float] = {}
        self._pairs: list[tuple[int, int]] = []
        self._sets: dict[int, frozenset] = {}
        self._geom_body = model.geom_bodyid

    # --- state ------------------------------------------------------------------------------------------
    def record_rest(self) -> None:
        """Remembers every task body's resting height (call after reset)."""
        self.rest_z = {b: float(self.data.xpos[self.h.body_id[b]][2]) for b in self.h.task_bodies}

    def refresh(self) -> None:
        n = self.data.ncon
        self._pairs = list(zip(self.data.contact.geom1[:n].tolist(), self.data.contact.geom2[:n].tolist())) if n else []

    def _set(self, geoms: np.ndarray) -> frozenset:
        key = id(geoms)
        s = self._sets.get(key)
        if s is None:
            s = self._sets[key] = frozenset(int(g) for g in geoms)
        return s

    def touching(self, geoms_a: np.ndarray, geoms_b: np.ndarray) -> bool:
        """Whether any geom of A is in contact with any geom of B (as of the last `refresh`)."""
        a, b = self._set(geoms_a), self._set(geoms_b)
        return any((g1 in a and g2 in b) or (g2 in a and g1 in b) for g1, g2 in self._pairs)

    def touching_anything_but(self, geoms: np.ndarray, allowed: np.ndarray) -> bool:
        """Whether any geom of `geoms` is in contact with a geom outside `geoms` and `allowed`."""
        a, ok = self._set(geoms), self._set(geoms) | self._set(allowed)
        return any((g1 in a and g2 not in ok) or (g2 in a and g1 not in ok) for g1, g2 in self._pairs)

    def bearing_on(self, geoms_a: np.ndarray, geoms_b: np.ndarray, min_normal_z: float = 0.5) -> bool:
        """Whether A touches B through a contact whose normal is mostly vertical (A rests on B or B on A; a
        side brushing a wall does not count)."""
        a, b = self._set(geoms_a), self._set(geoms_b)
        con = self.data.contact
        for i, (g1, g2) in enumerate(self._pairs):
            if ((g1 in a and g2 in b) or (g2 in a and g1 in b)) and abs(float(con[i].frame[2])) >= min_normal_z:
                return True
        return False

    def pos(self, body: str) -> np.ndarray:
        return self.data.xpos[self._body(body)]

    def speed(self, body: str) -> float:
        if body not in self.h.free_dof:
            return 0.0
        i = self.h.free_dof[body]
        return float(np.linalg.norm(self.data.qvel[i:i + 3]))

    def _body(self, body: str) -> int:
        try:
            return self.h.body_id[body]
        except KeyError:
            raise ValueError(f"unknown object {body!r} in this scene; valid objects: {list(self.h.task_bodies)}") from None

    def rise(self, body: str) -> float:
        return float(self.pos(body)[2] - self.rest_z.get(body, self.pos(body)[2]))

    # --- primitives ---------------------------------------------------------------------------------------
    def held(self, arm: str, body: str) -> bool:
        g = self._geoms(body)
        return self.touching(self.h.thumb_geoms[arm], g) and self.touching(self.h.finger_geoms[arm], g)

    def touched_by(self, arm: str, body: str) -> bool:
        return self.touching(self.h.hand_geoms[arm], self._geoms(body))

    def _geoms(self, body: str) -> np.ndarray:
        self._body(body)   # raises the unknown-object error
        return self.h.body_geoms[body]

    def drawer_opening(self) -> float:
        if self.h.drawer_qpos < 0:
            raise ValueError("this scene has no drawer")
        return float(self.data.qpos[self.h.drawer_qpos])

    def region(self, target: str):
        return region(self.model, self.data, target, self.h.table_z)

    # --- the eight PAs ------------------------------------------------------------------------------------
    def grasp(self, arm: str, body: str, target: str | None = None) -> bool:
        return self.held(arm, body) and self.rise(body) >= GRASP_RISE

    def lift(self, arm: str, body: str, target: str | None = None) -> bool:
        return self.held(arm, body) and self.rise(body) >= LIFT_HEIGHT

    def move(self, arm: str, body: str, target: str) -> bool:
        return (self.held(arm, body) and self.rise(body) >= 0.03
                and self.region(target).contains_xy(self.pos(body), margin=MOVE_MARGIN))

    def release(self, arm: str, body: str, target: str) -> bool:
        return (not self.touched_by(arm, body) and self.region(target).contains(self.pos(body))
                and self.speed(body) <= REST_SPEED)

    def hold(self, arm: str, body: str, target: str | None = None) -> bool:
        return self.held(arm, body) and self.rise(body) >= 0.03 and self.speed(body) <= HOLD_SPEED

    def pull(self, arm: str, body: str = "drawer", target: str | None = None) -> bool:
        return self.drawer_opening() >= DRAWER_OPEN

    def push(self, arm: str, body: str, target: str | None = None) -> bool:
        if body == "drawer":
            return self.drawer_opening() <= DRAWER_CLOSED
        p = self.pos(body)
        upright = tilt_of(self.data.xquat[self._body(body)]) <= UPRIGHT
        on_surface = self.rise(body) <= 0.012
        return self.region(target).contains_xy(p) and upright and on_surface

    def tilt(self, arm: str, body: str = "kettle", target: str = "cup") -> bool:
        return self.held(arm, body) and self.pouring()

    def pouring(self) -> bool:
        """The kettle tilted past the pour angle with its spout tip above and over the cup's mouth."""
        tip = self.data.site_xpos[self.h.site_id["kettle_spout_tip"]]
        mouth = self.data.site_xpos[self.h.site_id["cup_mouth"]]
        tilted = tilt_of(self.data.xquat[self._body("kettle")]) >= POUR_ANGLE
        return tilted and float(np.hypot(*(tip[:2] - mouth[:2]))) <= SPOUT_TOL and tip[2] > mouth[2]

    def check(self, pa: str, arm: str, body: str, target: str | None) -> bool:
        """Success of primitive action `pa` by `arm` on `body` (toward `target`)."""
        fn = getattr(self, pa, None) if pa in PA_NAMES else None
        if fn is None:
            raise ValueError(f"unknown primitive action {pa!r}; valid: {list(PA_NAMES)}")
        return bool(fn(arm, body, target))


PA_NAMES = ("grasp", "release", "pull", "push", "hold", "lift", "move", "tilt")
