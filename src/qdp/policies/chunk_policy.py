"""Runtime of the point-cloud baselines (BC, DP3): cloud + proprioception -> action chunks.

Same interface as QDP's runtime (``act``, ``act_batch``, ``done``, ``reset``, ``reset_env``), so the
evaluation swaps one for the other. The baselines estimate no part states, so how a skill ends is a
choice (``termination``):

- ``"learned"`` (the default): the model's progress head (:class:`qdp.policies.cloud_data.CloudChunkModel`)
  says how far into the skill the observation is; when the progress predicted with a chunk reaches
  ``done_progress``, the skill ends once that chunk has been executed. It reads only the cloud and
  the proprioception, so it runs on a rig.
- ``"privileged"``: the simulator's success predicate, an oracle QDP's runtime does not get (the
  baselines' termination before issue 23). Refused on rig observations.

Either way the skill also ends at its time-out.

``model`` is one model for every skill, or ``{skill: model}`` (a skill's own model, trained on its
windows alone: ``qdp train bc --skill grasp``); the models share the cloud and the observed steps.
"""

from __future__ import annotations

from collections import deque

import numpy as np
import torch

from qdp.assembly.furniture import FurnitureSpec, get_furniture
from qdp.assembly.predicates import skill_succeeded
from qdp.assembly.skills import Query, Skill
from qdp.perception.synthetic import SyntheticCloud
from qdp.policies.cloud_data import agent_state
from qdp.policies.qdp.states import clip_gripper_width, ee_state


TERMINATIONS = ("learned", "privileged")


def check_termination(termination: str) -> str:
    if termination not in TERMINATIONS:
        raise ValueError(f"unknown termination {termination!r}; choose one of {list(TERMINATIONS)}")
    return termination


class ChunkPolicy:
    def __init__(self, furniture: FurnitureSpec | str, model, cloud_source=None, seed: int = 0, n_envs: int = 1,
                 device: str = "cpu", timeouts: dict | None = None, termination: str = "learned",
                 done_progress: float = 0.97):
        self.spec = get_furniture(furniture) if isinstance(furniture, str) else furniture
        models = dict(model) if isinstance(model, dict) else {s: model for s in Skill}
        self.models = {Skill(k): m.eval().to(device) for k, m in models.items()}
        missing = sorted(s.name.lower() for s in set(Skill) - set(self.models))
        if missing:
            raise ValueError(f"no model for the skills {missing}: give one model, or one per skill")
        self.model = self.models[Skill.STABILIZE]
        self.cfg = self.model.cfg
        for sk, m in self.models.items():
            for f in ("n_points", "table", "n_obs_steps"):
                if getattr(m.cfg, f) != getattr(self.cfg, f):
                    raise ValueError(f"the {sk.name.lower()} model's {f} is {getattr(m.cfg, f)!r}, the stabilize "
                                     f"model's {getattr(self.cfg, f)!r}: the skills' models must share the cloud "
                                     "and the observed steps")
        if cloud_source is None:
            cloud_source = SyntheticCloud(self.spec, n_points=self.cfg.n_points, table=self.cfg.table, seed=seed)
        self.cloud_source = cloud_source
        self.device = torch.device(device)
        self.n_envs = n_envs
        self.timeouts = timeouts or {}
        self.termination = check_termination(termination)
        if not 0.0 < done_progress <= 1.0:
            raise ValueError(f"done_progress must be in (0, 1], got {done_progress}")
        untrained = sorted(sk.name.lower() for sk, m in self.models.items()
                           if not getattr(m.cfg, "progress_weight", 0.0))
        if termination == "learned" and untrained:
            raise ValueError(f"the {getattr(self.model, 'kind', 'model')} model of {untrained} was trained without a "
                             "progress head (progress_weight 0): it cannot end skills by itself; retrain it or use "
                             "termination='privileged' (the paper-protocol oracle)")
        self.done_progress = float(done_progress)
        self.seed = seed
        self.reset(seed)

    def reset(self, seed: int | None = None) -> None:
        if seed is not None:
            self.seed = seed
        self.gen = torch.Generator().manual_seed(int(self.seed))
        self.slots = [self._slot() for _ in range(self.n_envs)]

    def _slot(self) -> dict:
        return {"query": None, "hist": deque(maxlen=self.cfg.n_obs_steps), "queue": deque(), "steps": 0,
                "progress": 0.0}

    def reset_env(self, env: int, seed: int | None = None) -> None:
        self.slots[env] = self._slot()

    def act_batch(self, obs_list: list[dict], queries: list[Query], envs: list[int] | None = None) -> np.ndarray:
        envs = list(range(len(obs_list))) if envs is None else list(envs)
        due = []
        for b, (e, o, q) in enumerate(zip(envs, obs_list, queries)):
            s = self.slots[e]
            if s["query"] != q:
                if not 0 <= q.part < self.spec.n_parts:
                    raise ValueError(f"query part {q.part} does not exist in {self.spec.name}")
                s.update(self._slot(), query=q)
            r = o["robot"]
            ee = ee_state(r["ee_pos"], r["ee_quat"], np.asarray(r["gripper_width"]).reshape(1))
            s["hist"].append(agent_state(ee, int(q.skill)))
            while len(s["hist"]) < self.cfg.n_obs_steps:
                s["hist"].appendleft(s["hist"][0])
            if not s["queue"]:
                due.append(b)
        if due:
            pts = {b: np.asarray(self.cloud_source.cloud(clip_gripper_width(obs_list[b])).points, np.float32) for b in due}
            groups: dict[int, list[int]] = {}  # one batch per model, in the order the environments come
            for b in due:
                groups.setdefault(id(self.models[Skill(queries[b].skill)]), []).append(b)
            for group in groups.values():
                model = self.models[Skill(queries[group[0]].skill)]
                agent = np.stack([np.stack(self.slots[envs[b]]["hist"]) for b in group])
                chunk, progress = model.predict(torch.from_numpy(np.stack([pts[b] for b in group])).to(self.device),
                                                torch.as_tensor(agent, dtype=torch.float32, device=self.device),
                                                generator=self.gen, with_progress=True)
                chunk, progress = chunk.cpu().numpy(), progress.cpu().numpy()
                start = model.cfg.n_obs_steps - 1
                for b, c, p in zip(group, chunk, progress):
                    self.slots[envs[b]]["queue"].extend(c[start:start + model.cfg.n_action_steps])
                    self.slots[envs[b]]["progress"] = float(p)
        out = np.empty((len(envs), 10))
        for b, e in enumerate(envs):
            out[b] = self.slots[e]["queue"].popleft()
            self.slots[e]["steps"] += 1
        return out

    def act(self, obs: dict, query: Query) -> np.ndarray:
        return self.act_batch([obs], [query], [0])[0]

    def done(self, obs: dict, query: Query, env: int = 0) -> bool:
        s = self.slots[env]
        if s["query"] != query:
            return False
        if s["steps"] >= self.timeouts.get(Skill(query.skill), 10**9):
            return True
        if self.termination == "learned":
            return not s["queue"] and s["progress"] >= self.done_progress
        if "parts" not in obs:
            raise ValueError("termination='privileged' reads the simulator's part poses, which a rig observation "
                             "does not hold: use termination='learned' on the deployable path")
        return bool(skill_succeeded(self.spec, obs, query))
