"""The `composer` backend: plans by composing retrieved PA entries with their preconditions. No language model.

For each clause of the request it takes the retrieved PA (eq. (1)), finds the objects and target the clause
names in Env_d, and adds that PA together with the PAs its preconditions need in the current symbolic state
(a release needs the object held over the target: grasp, lift, move first; a pour needs the cup held at the
pour spot by the other hand). Arms go by side of the table; coordination follows from shared targets (the
second arm enters a shared container after the first released), containers (pushed after every release into
them) and pours (the holder waits for the pour). Durations are the DPA's typical durations per PA and arm.
Deterministic, offline; its replies say ``"backend": "composer"`` and nothing else.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

from maptca.planner.request import PlanRequest
from maptca.planner.schedule import finish_times
from maptca.planner.schema import PlannerReply, PlanStep
from maptca.planner.rewards_default import default_reward_terms

GENERIC_PLURAL = re.compile(r"\b(two|both|all|them|objects|items|fruits|things)\b", re.IGNORECASE)
PRONOUN = re.compile(r"\b(it|them)\b", re.IGNORECASE)
TARGET_WORDS = {"bowl": "bowl", "drawer": "drawer", "tray": "tray", "serv": "serve_zone", "person": "person_zone",
                "cup": "cup", "mug": "cup"}
CONTAINERS = ("bowl", "drawer", "tray")
DEFAULT_DURATION = 2.0


@dataclass
class _State:
    held: dict[str, str] = field(default_factory=dict)      # object -> arm holding it
    lifted: set[str] = field(default_factory=set)
    over: dict[str, str] = field(default_factory=dict)      # object -> target it hangs over
    released_into: dict[str, list[str]] = field(default_factory=dict)   # target -> step ids of releases into it


class Composer:
    """Builds a `PlannerReply` from a `PlanRequest` (see the module docstring)."""

    name = "composer"

    def plan(self, req: PlanRequest) -> PlannerReply:
        env_d = req.env_d
        self.req, self.steps, self.state = req, [], _State()
        self.objects = {o["body"]: o for o in env_d["objects"]}
        self.slot = [b for b, o in self.objects.items() if "kind" in o]
        last: list[str] = []
        for clause, hits in req.retrieved:
            pa = hits[0].pa
            target = self._target_in(clause, pa)
            objs = self._objects_in(clause, pa, last, target)
            for obj in objs:
                self._achieve(pa, obj, target)
            # what "it" / "them" of the next clause refers to: the last object this clause names, else its objects
            mentioned = self._mentioned(clause)
            last = mentioned[-1:] if mentioned and pa == "tilt" else (objs or last)
        rewards = default_reward_terms(self.steps, env_d)
        note = self._coordination_note()
        return PlannerReply(steps=self.steps, rewards=rewards, coordination=note)

    # --- reading the clause -----------------------------------------------------------------------------
    def _target_in(self, clause: str, pa: str) -> str | None:
        low = clause.lower()
        found = [t for w, t in TARGET_WORDS.items() if w in low and t in self.req.env_d["targets"]]
        if pa == "tilt":
            return "cup" if "cup" in self.objects else (found[0] if found else None)
        found = [t for t in found if t not in self.objects or t in CONTAINERS or pa != "push"]
        return found[-1] if found else None

    def _mentioned(self, clause: str) -> list[str]:
        """The scene bodies the clause names, in the order it first names them."""
        low = clause.lower()
        found = sorted((m.start(), b) for b, o in self.objects.items()
                       for m in re.finditer(rf"\b{re.escape(o['name'])}\b", low))
        return list(dict.fromkeys(b for _, b in found))

    def _objects_in(self, clause: str, pa: str, last: list[str], target: str | None) -> list[str]:
        low = clause.lower()
        named = [b for b in self._mentioned(clause) if b != target]
        if pa == "tilt":
            return [b for b in self.objects if b == "kettle"] or named[:1]
        if pa in ("push", "pull"):
            if "drawer" in low and "drawer" in self.objects:
                return ["drawer"]
            if named:
                return named[:1]
            if PRONOUN.search(low) and last:
                return last[-1:]
            # "push serve": the movable container on the table
            return [b for b in self.objects if b in CONTAINERS][:1]
        if named:
            return named
        if GENERIC_PLURAL.search(low) or PRONOUN.search(low):
            return list(last) if PRONOUN.search(low) and last else list(self.slot)
        return list(self.slot[:1])

    # --- symbolic planning ------------------------------------------------------------------------------
    def _arm_for(self, obj: str) -> str:
        if obj in self.state.held:
            return self.state.held[obj]
        y = self.objects[obj]["position"][1]
        return "left" if y >= 0 else "right"

    def _free_arm(self, prefer: list[str]) -> str:
        """The arm without an object in hand that is idle first (ties: the first of `prefer`)."""
        busy = set(self.state.held.values())
        ends = finish_times(self.steps)
        free = [a for a in prefer if a not in busy] or prefer
        return min(free, key=lambda a: max([ends[s.id] for s in self.steps if s.arm == a], default=0.0))

    def _add(self, arm: str, pa: str, obj: str, target: str | None = None, after: tuple[str, ...] = ()) -> str:
        sid = f"{arm}/{pa}/{obj}"
        if any(s.id == sid for s in self.steps):
            return sid
        dur = self.req.durations.get(pa, {}).get(arm) or DEFAULT_DURATION
        self.steps.append(PlanStep(id=sid, arm=arm, pa=pa, object=obj, target=target, duration_s=round(dur, 2),
                                   after=[a for a in after if a != sid]))
        return sid

    def _achieve(self, pa: str, obj: str, target: str | None) -> None:
        st = self.state
        if pa == "grasp":
            if obj not in st.held:
                arm = self._arm_for(obj)
                self._add(arm, "grasp", obj)
                st.held[obj] = arm
        elif pa == "lift":
            self._achieve("grasp", obj, None)
            if obj not in st.lifted:
                self._add(st.held[obj], "lift", obj)
                st.lifted.add(obj)
        elif pa == "move":
            self._achieve("lift", obj, None)
            if target and st.over.get(obj) != target:
                arm = st.held[obj]
                # a shared container: enter it after the other arm has released into it
                waits = tuple(sid for sid in st.released_into.get(target, []) if not sid.startswith(arm))
                self._add(arm, "move", obj, target, waits)
                st.over[obj] = target
        elif pa == "release":
            if target is None:
                return
            self._achieve("move", obj, target)
            arm = st.held.pop(obj)
            sid = self._add(arm, "release", obj, target)
            st.lifted.discard(obj)
            st.over.pop(obj, None)
            st.released_into.setdefault(target, []).append(sid)
        elif pa == "hold":
            self._achieve("lift", obj, None)
            self._add(st.held[obj], "hold", obj)
        elif pa == "tilt":
            self._pour(obj, target)
        elif pa == "pull":
            self._add(self._free_arm(["left", "right"]), "pull", obj)
        elif pa == "push":
            self._push(obj, target)

    def _pour(self, kettle: str, cup: str | None) -> None:
        st = self.state
        self._achieve("lift", kettle, None)
        arm = st.held[kettle]
        after: tuple[str, ...] = ()
        if cup in self.objects:
            # the other hand brings the cup to the pour spot and holds it there while this one pours
            if "pour_spot" in self.req.env_d["targets"]:
                self._achieve("move", cup, "pour_spot")
            else:
                self._achieve("lift", cup, None)
            after = ([s.id for s in self.steps if s.object == cup][-1],)
        tilt = self._add(arm, "tilt", kettle, cup, after)
        if cup in st.held:
            self._add(st.held[cup], "hold", cup, after=after)
        self._add(arm, "hold", kettle, after=(tilt,))

    def _push(self, obj: str, target: str | None) -> None:
        st = self.state
        if obj in st.held:   # a held object slid along the table: after everything else done to it
            arm = st.held[obj]
            others = tuple(s.id for s in self.steps if s.arm != arm)[-1:]
            self._add(arm, "push", obj, target, others)
            st.held.pop(obj)
            return
        # a container or door: pushed after every release into it, by the arm that released into it last (its
        # hand is already there; measured on LH_demo synthesis over 30 scenes: lh2 0.83 and lh4 0.97 this way,
        # 0.73 and 0.73 with the arm that was free first), else by the arm that is free first
        into = obj if obj in CONTAINERS else None
        waits = tuple(st.released_into.get(into, [])) if into else ()
        by_id = {s.id: s for s in self.steps}
        arm = by_id[waits[-1]].arm if waits and waits[-1] in by_id else self._free_arm(["left", "right"])
        self._add(arm, "push", obj, target if obj != "drawer" else None, waits)

    def _coordination_note(self) -> str:
        cross = [(s.id, a) for s in self.steps for a in s.after if a.split("/")[0] != s.arm]
        if not cross:
            return "The arms work asynchronously; no step waits for the other arm."
        return "; ".join(f"{sid} waits for {a}" for sid, a in cross)[:400]
