"""The default planner backend (``--backend offline``): deterministic rules over the marks'
geometric state, **not a VLM**.

It answers the planner's prompts as a VLM client would (:class:`~qdp.planner.vlm.VlmClient`),
but from ``request.facts`` instead of the images, so the whole hierarchy runs without a network
or a model. See :class:`RuleBasedPlanner` for what it perceives and how it chooses.
"""

from __future__ import annotations

import json

import numpy as np

from qdp.planner.vlm import VlmError, VlmRequest

RAISED = 0.015       # m: a leg whose lowest visible point is this far above the table is off it
HOLE_RADIUS = 0.025  # m: a raised leg this close (xy) to a hole stands in it
CORNER_TOL = 0.02    # m: tabletop centre this close to the fixture-corner pose is in the corner
IN_AIR = 0.04       # m: a leg whose lowest visible point is this high, not in a hole, is held ...
HELD_GAP = 0.03     # m: ... when the gripper's box comes this close to the leg's (or is unseen)
POINT_GATE = 15.0    # px: w/o marks, history statements attach to an object this close


class RuleBasedPlanner:
    """A deterministic, rule-based scene reasoner: **not a VLM**.

    It answers the planner's prompts from the geometric state of the marks (``request.facts``)
    and from its own earlier answers in the conversation, so the whole pipeline runs without a
    network. What it perceives, by design, is what a VLM reads off a still image:

    - components by shape: the robot reaches highest, the tabletop is the largest flat part,
      legs are the remaining parts of leg size;
    - per leg: on the table (standing, or fallen over), held (raised and touching the robot
      in the image at the same depth, or more than 4 cm in the air with the robot's hand at it
      -- a leg whose lower part is hidden behind a nearer one also looks raised), or standing in
      a hole (which hole, with marks); per tabletop: in the fixture corner or not (its centre
      within 2 cm of the corner pose);
    - **not** how far a leg's thread is turned: a leg that was only inserted looks like a
      screwed one. The history resolves it (the last skill on that leg, and the progress it
      stated before); a leg found in a hole with nothing in the history about it is taken as
      screwed.

    With marks it refers to objects by mark id, and a history statement about mark ``k`` is
    about mark ``k`` now (the tracker keeps ids). Without marks it refers to objects by pixel
    (the centre of an object's bounding box, a coarse pointing) and re-attaches its history
    statements to the object nearest the remembered pixel (within :data:`POINT_GATE` px);
    objects that moved further lose their history.

    Rules of choice: done if every leg is screwed; else stabilize if the tabletop is out of
    the corner; else insert a held leg into
    the free hole with the lowest mark id (w/o marks: the leftmost free hole); else screw an
    inserted leg; else grasp the free leg with the lowest mark id (w/o marks: the leftmost) —
    with marks preferring legs that stand upright and, when the previous decision was a grasp
    whose leg is still on the table (it failed), another leg; else done.
    """

    name = "offline-rule-based-reasoner"

    def complete(self, request: VlmRequest) -> str:
        f = request.facts
        if not f or "current" not in f:
            raise VlmError("the rule-based planner needs request.facts (the marks' geometric state); "
                           "it cannot read images")
        mode = f.get("mode", "marks")
        fn = {("identify", "marks"): self._identify_marks, ("identify", "points"): self._identify_points,
              ("replan", "marks"): self._replan_marks, ("replan", "points"): self._replan_points,
              ("plan_once", "marks"): self._plan_marks, ("plan_once", "points"): self._plan_points}
        if (request.kind, mode) not in fn:
            raise VlmError(f"the rule-based planner does not answer {request.kind!r} in mode {mode!r}")
        return json.dumps(fn[(request.kind, mode)](request))

    # ---------------------------------------------------------- perception
    @staticmethod
    def _classify(regions: list[dict]) -> tuple[dict | None, dict | None, list[dict]]:
        """(tabletop, gripper, legs) among visible regions, by shape."""
        vis = [r for r in regions if r["visible"]]
        if not vis:
            return None, None, []
        grip = max(vis, key=lambda r: r["hi"][2])
        if grip["hi"][2] < 0.12:
            grip = None
        rest = [r for r in vis if r is not grip]
        ext = lambda r: np.subtract(r["hi"], r["lo"])
        flat = [r for r in rest if ext(r)[2] < 0.06 and max(ext(r)[:2]) > 0.09]
        top = max(flat, key=lambda r: max(ext(r)[:2])) if flat else None
        legs = [r for r in rest if r is not top and 0.02 <= float(np.max(ext(r))) <= 0.15]
        return top, grip, legs

    @staticmethod
    def _leg_state(r: dict, holes: list[dict], table_z: float, top_box=None, gripper=None) -> tuple[str, dict | None]:
        """("on_table" | "held" | "in_hole", the hole it stands in or None). A raised leg that
        is neither in a hole nor at the gripper's fingertips has fallen over (on_table)."""
        if r["lo"][2] <= table_z + RAISED:
            return "on_table", None
        xy = np.asarray(r["centroid"][:2])
        best = None
        for h in holes:
            d = float(np.linalg.norm(np.asarray(h["position"][:2]) - xy))
            if d < HOLE_RADIUS and (best is None or d < best[0]):
                best = (d, h)
        if best is not None:
            return "in_hole", best[1]
        if top_box is not None:
            lo, hi = top_box
            if np.all(xy >= lo) and np.all(xy <= hi):
                return "in_hole", None
        if gripper is not None and gripper.get("_ref") in [_point_key(t) for t in r.get("touching", [])]:
            return "held", None
        if r["lo"][2] > table_z + IN_AIR:  # nothing below it could carry it but the gripper ...
            if gripper is None or _box_gap(r, gripper) <= HELD_GAP:
                return "held", None
            # ... which is elsewhere: the leg's lower part is hidden behind a nearer object
        return "on_table", None

    @staticmethod
    def _history(request: VlmRequest) -> list[tuple[dict, dict]]:
        """(facts, answer object) of the history entries, oldest first."""
        answers = []
        msgs = request.messages
        for k, m in enumerate(msgs[:-1]):
            # An answer the planner rejected is followed by its retry prompt (text, no image),
            # an accepted one by the next image: only accepted answers are history.
            if m.role == "assistant" and msgs[k + 1].images:
                try:
                    answers.append(json.loads(m.text))
                except json.JSONDecodeError:
                    answers.append({})
        past = request.facts.get("history", [])
        # The identification answer (if in the conversation) comes before the history entries.
        answers = answers[len(answers) - len(past):] if past else []
        return list(zip(past, answers))

    # ---------------------------------------------------------- marks mode
    def _identify_marks(self, request: VlmRequest) -> dict:
        cur = request.facts["current"]
        top, grip, legs = self._classify(cur["regions"])
        if top is None:
            raise VlmError("rule-based planner: no region looks like a tabletop in this image")
        only = request.facts.get("scene", {}).get("target_marks")
        if only is not None:  # the task names the legs to assemble (one_leg)
            legs = [r for r in legs if r["id"] in set(only)]
        return {"primary": top["id"], "secondary": sorted(r["id"] for r in legs),
                "contacts": [h["id"] for h in cur["holes"]], "gripper": None if grip is None else grip["id"]}

    def _scene_marks(self, request: VlmRequest):
        f = request.facts
        ident, scene, cur = f["identification"], f["scene"], f["current"]
        regions = {r["id"]: r for r in cur["regions"]}
        holes = [h for h in cur["holes"] if h["id"] in set(ident["contacts"])]
        top = regions.get(ident["primary"])
        if holes:
            centre = np.mean([h["position"][:2] for h in holes], axis=0)
        else:
            centre = (np.asarray(top["lo"][:2]) + top["hi"][:2]) / 2
        in_corner = float(np.linalg.norm(centre - np.asarray(scene["corner"]))) < CORNER_TOL
        history = self._history(request)
        grip = regions.get(ident["gripper"]) if ident.get("gripper") is not None else None
        grip = {**grip, "_ref": grip["id"]} if grip is not None and grip["visible"] else None
        legs = {}
        for lid in ident["secondary"]:
            r = regions.get(lid)
            if r is None or not r["visible"]:  # last place it was seen, if the history has it
                r = next((p for hf, _ in reversed(history) for p in hf["regions"]
                          if p.get("id") == lid and p["visible"]), None)
            legs[lid] = ("unknown", None) if r is None else self._leg_state(r, holes, scene["table_z"], gripper=grip)
        return ident, scene, holes, in_corner, history, legs

    @staticmethod
    def _beliefs(history, key) -> tuple[dict, dict]:
        """Thread states {target: "inserted"|"screwed"} and last stated states from history."""
        thread, stated = {}, {}
        for _, a in history:
            for e in a.get("progress", []):
                k = key(e.get("target"))
                stated[k] = e.get("state")
                if e.get("state") in ("inserted", "screwed"):
                    thread[k] = e["state"]
            if a.get("skill") in ("insert", "screw"):
                k = key(a.get("contact") if key is _point_key else a.get("part"))
                thread[k] = "inserted" if a["skill"] == "insert" else "screwed"
                stated[k] = thread[k]
        return thread, stated

    def _replan_marks(self, request: VlmRequest) -> dict:
        ident, scene, holes, in_corner, history, legs = self._scene_marks(request)
        thread, stated = self._beliefs(history, lambda t: t)
        progress = [{"target": ident["primary"], "state": "in_corner" if in_corner else "out_of_corner"}]
        notes = []
        if stated.get(ident["primary"]) == "in_corner" and not in_corner:
            notes.append(f"tabletop {ident['primary']} was moved out of the corner")
        occupied, states = {}, {}
        for lid, (s, h) in legs.items():
            if s == "in_hole":
                s = thread.get(lid, "screwed")
                if h is not None:
                    occupied[h["id"]] = lid
            if stated.get(lid) in ("inserted", "screwed") and s in ("on_table", "held"):
                notes.append(f"leg {lid} is out of its hole")
            states[lid] = s
            progress.append({"target": lid, "state": s})
        free_holes = sorted(h["id"] for h in holes if h["id"] not in occupied)
        n_screwed = sum(s == "screwed" for s in states.values())
        hole_of = {lid: hid for hid, lid in occupied.items()}
        if n_screwed >= scene["n_legs"]:
            act = ("done", None, None, "every leg is screwed")
        elif not in_corner:
            act = ("stabilize", ident["primary"], None, "the tabletop is not in the corner fixture")
        elif any(s == "held" for s in states.values()) and free_holes:
            lid = min(k for k, s in states.items() if s == "held")
            act = ("insert", lid, free_holes[0], f"leg {lid} is held; hole {free_holes[0]} is free")
        elif any(s == "inserted" and k in hole_of for k, s in states.items()):
            lid = min(k for k, s in states.items() if s == "inserted" and k in hole_of)
            act = ("screw", lid, hole_of[lid], f"leg {lid} was inserted into hole {hole_of[lid]}, not yet screwed")
        elif n_screwed >= scene["n_legs"]:
            act = ("done", None, None, "every leg is screwed")
        elif any(s == "on_table" for s in states.values()) and free_holes:
            lid, why = self._pick_leg(request, [k for k, s in states.items() if s == "on_table"], history)
            act = ("grasp", lid, None, f"leg {lid} is still on the table{why}")
        else:
            act = ("done", None, None, "no leg left that I can act on")
        return {"reasoning": act[3], "progress": progress, "perturbation": "; ".join(notes) or None,
                "skill": act[0], "part": act[1], "contact": act[2]}

    @staticmethod
    def _pick_leg(request: VlmRequest, on_table: list, history) -> tuple:
        """The leg to grasp among those on the table: the lowest mark id, preferring legs that
        stand upright (a fallen leg lies flat: wider than tall in the image's depth extent) and
        avoiding the leg of the previous decision when that was a grasp and the leg is still on
        the table (the grasp failed). Falls back to any leg on the table."""
        regions = {r["id"]: r for r in request.facts["current"]["regions"]}

        def standing(k):
            r = regions.get(k)
            if r is None:
                return False
            ext = np.subtract(r["hi"], r["lo"])
            return bool(ext[2] > max(ext[0], ext[1]))

        failed = None
        if history:
            last = history[-1][1]
            if last.get("skill") == "grasp" and last.get("part") in on_table:
                failed = last["part"]
        for pool, why in (([k for k in on_table if standing(k) and k != failed], ""),
                          ([k for k in on_table if k != failed], ""), (on_table, "")):
            if pool:
                lid = min(pool)
                if failed is not None and lid != failed:
                    why = f"; the grasp of leg {failed} failed, so I try another leg"
                elif not standing(lid):
                    why = " (lying on its side)"
                return lid, why
        raise VlmError("rule-based planner: no leg on the table to grasp")

    def _plan_marks(self, request: VlmRequest) -> dict:
        ident, scene, holes, in_corner, _, legs = self._scene_marks(request)
        plan = [] if in_corner else [{"skill": "stabilize", "part": ident["primary"], "contact": None}]
        used = {h["id"] for lid, (s, h) in legs.items() if s == "in_hole" and h is not None}
        free = [h["id"] for h in sorted(holes, key=lambda h: h["id"]) if h["id"] not in used]
        todo = sorted(lid for lid, (s, _) in legs.items() if s in ("on_table", "held"))
        for lid, hid in zip(todo[: scene["n_legs"] - len(used)], free):
            plan += [{"skill": "grasp", "part": lid, "contact": None},
                     {"skill": "insert", "part": lid, "contact": hid},
                     {"skill": "screw", "part": lid, "contact": hid}]
        return {"reasoning": "stabilize, then grasp, insert and screw each leg in mark order", "plan": plan}

    # ---------------------------------------------------------- points mode
    @staticmethod
    def _pointing(r: dict) -> list[int]:
        b = r["bbox"]
        return [int(round((b[0] + b[2]) / 2)), int(round((b[1] + b[3]) / 2))]

    def _identify_points(self, request: VlmRequest) -> dict:
        cur = request.facts["current"]
        top, grip, legs = self._classify(cur["regions"])
        if top is None:
            raise VlmError("rule-based planner: no region looks like a tabletop in this image")
        return {"primary": self._pointing(top), "secondary": [self._pointing(r) for r in legs],
                "contacts": [[int(round(h["pixel"][0])), int(round(h["pixel"][1]))] for h in cur["holes"]],
                "gripper": None if grip is None else self._pointing(grip)}

    def _scene_points(self, request: VlmRequest):
        f = request.facts
        scene, cur = f["scene"], f["current"]
        top, grip, legs = self._classify(cur["regions"])
        if top is None:
            raise VlmError("rule-based planner: no region looks like a tabletop in this image")
        lo, hi = np.asarray(top["lo"][:2]) - 0.01, np.asarray(top["hi"][:2]) + 0.01
        centre = (np.asarray(top["lo"][:2]) + top["hi"][:2]) / 2
        in_corner = float(np.linalg.norm(centre - np.asarray(scene["corner"]))) < CORNER_TOL
        holes = [h for h in cur["holes"] if h["visible"] and not h["covered"]]
        if grip is not None:
            grip = {**grip, "_ref": tuple(self._pointing(grip))}
        states = [self._leg_state(r, [], scene["table_z"], (lo, hi), grip)[0] for r in legs]
        return scene, top, legs, states, holes, in_corner

    def _replan_points(self, request: VlmRequest) -> dict:
        scene, top, legs, states, holes, in_corner = self._scene_points(request)
        history = self._history(request)
        thread, _ = self._beliefs(history, _point_key)

        def recall(r, table):
            fp = np.asarray(r["foot_pixel"])
            best = None
            for k, s in table.items():
                d = float(np.linalg.norm(np.asarray(k) - fp))
                if d < POINT_GATE and (best is None or d < best[0]):
                    best = (d, s)
            return None if best is None else best[1]

        progress = [{"target": self._pointing(top), "state": "in_corner" if in_corner else "out_of_corner"}]
        final = []
        for r, s in zip(legs, states):
            if s == "in_hole":
                s = recall(r, thread) or "screwed"
            final.append(s)
            # State the leg by its foot (where it touches the table or hole): that is where it
            # will be looked for next time.
            progress.append({"target": [int(round(r["foot_pixel"][0])), int(round(r["foot_pixel"][1]))], "state": s})
        order = sorted(range(len(legs)), key=lambda k: legs[k]["bbox"][0])
        free_holes = sorted(holes, key=lambda h: h["pixel"][0])
        pix = lambda p: [int(round(p[0])), int(round(p[1]))]
        held = [k for k in order if final[k] == "held"]
        inserted = [k for k in order if final[k] == "inserted"]
        free = [k for k in order if final[k] == "on_table"]
        if sum(s == "screwed" for s in final) >= scene["n_legs"]:
            act = ("done", None, None, "every leg is screwed")
        elif not in_corner:
            act = ("stabilize", self._pointing(top), None, "the tabletop is not in the corner fixture")
        elif held and free_holes:
            act = ("insert", self._pointing(legs[held[0]]), pix(free_holes[0]["pixel"]), "a leg is held")
        elif inserted:
            r = legs[inserted[0]]
            act = ("screw", self._pointing(r), pix(r["foot_pixel"]), "a leg was inserted, not yet screwed")
        elif sum(s == "screwed" for s in final) >= scene["n_legs"]:
            act = ("done", None, None, "every leg is screwed")
        elif free and free_holes:
            act = ("grasp", self._pointing(legs[free[0]]), None, "a leg is still on the table")
        else:
            act = ("done", None, None, "no leg left that I can act on")
        return {"reasoning": act[3], "progress": progress, "perturbation": None,
                "skill": act[0], "part": act[1], "contact": act[2]}

    def _plan_points(self, request: VlmRequest) -> dict:
        _, top, legs, states, holes, in_corner = self._scene_points(request)
        plan = [] if in_corner else [{"skill": "stabilize", "part": self._pointing(top), "contact": None}]
        free = sorted((r for r, s in zip(legs, states) if s != "in_hole"), key=lambda r: r["bbox"][0])
        for r, h in zip(free, sorted(holes, key=lambda h: h["pixel"][0])):
            hp = [int(round(h["pixel"][0])), int(round(h["pixel"][1]))]
            plan += [{"skill": "grasp", "part": self._pointing(r), "contact": None},
                     {"skill": "insert", "part": self._pointing(r), "contact": hp},
                     {"skill": "screw", "part": self._pointing(r), "contact": hp}]
        return {"reasoning": "stabilize, then each leg from left to right", "plan": plan}


def _box_gap(a: dict, b: dict) -> float:
    """Distance (m) between the 3-D boxes (``lo``, ``hi``) of two regions; 0 where they overlap."""
    gap = np.maximum(0.0, np.maximum(np.asarray(a["lo"]) - b["hi"], np.asarray(b["lo"]) - a["hi"]))
    return float(np.linalg.norm(gap))


def _point_key(t):
    return tuple(t) if isinstance(t, list) else t
