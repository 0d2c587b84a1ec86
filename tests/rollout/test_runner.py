"""The one episode runner: time-outs, judging, batching across environments, the Episode contract."""

import numpy as np

from qdp.assembly.skills import NO_CONTACT, SKILL_TIMEOUTS, Query, Skill
from qdp.rollout.runner import PolicyBatch, QueryList, run_episodes, run_task


class _Hold:
    """Keeps the hand where it is, never done: every skill runs to its budget."""

    def __init__(self):
        self.resets, self.batch_calls = [], []

    def _a(self, obs):
        from qdp.assembly.transforms import quat_to_mat
        from qdp.assembly.transforms import rot6d_action

        return rot6d_action(obs["robot"]["ee_pos"], quat_to_mat(obs["robot"]["ee_quat"]), -1.0)

    def reset(self, seed=None):
        self.resets.append(seed)

    def act(self, obs, q):
        return self._a(obs)

    def done(self, obs, q):
        return False


class _HoldBatched(_Hold):
    def reset_env(self, env, seed=None):
        self.resets.append((env, seed))

    def act_batch(self, obs_list, queries, envs):
        self.batch_calls.append(list(envs))
        return np.stack([self._a(o) for o in obs_list])

    def done(self, obs, q, env=0):
        return False


def test_a_skill_ends_at_its_time_out_and_is_judged_by_the_predicate(one_leg_env):
    spec = one_leg_env.furniture
    obs, _ = one_leg_env.reset(seed=3)
    base = spec.part_id(spec.base)
    seen = []
    res, last = run_task(one_leg_env, _Hold(), [Query(Skill.STABILIZE, base, NO_CONTACT),
                                                Query(Skill.GRASP, 1, NO_CONTACT)],
                         seed=3, order=[], obs=obs, skill_timeouts={Skill.STABILIZE: 4},
                         on_step=lambda o, a, q, first: seen.append(first))
    (o,) = res.outcomes  # chained: the failed stabilize ends the episode
    assert (o.skill, o.steps, o.policy_done, o.success, o.cause) == ("stabilize", 4, False, False, "manipulation")
    assert seen == [True, False, False, False] and res.steps == 4 and not res.success
    assert last is not obs
    assert SKILL_TIMEOUTS[Skill.SCREW] == 450  # defined once, in qdp.assembly.skills


def test_lockstep_batches_one_policy_call_per_step_over_live_environments():
    from qdp.rollout.runner import default_setup
    from qdp.sim.env import AssemblyEnv

    envs = [AssemblyEnv(furniture="one_leg") for _ in range(2)]
    pol = _HoldBatched()
    # three episodes on two environments: the third starts where the first ended
    eps = [QueryList(s, default_setup, skill_timeouts={Skill.STABILIZE: 3 + s}) for s in range(3)]
    recs = run_episodes(envs, PolicyBatch(lambda n: pol, 2), eps)
    assert [r.seed for r in recs] == [0, 1, 2] and [r.outcomes[0].steps for r in recs] == [3, 4, 5]
    assert pol.resets == [(0, 0), (1, 1), (0, 2)]
    assert pol.batch_calls[:3] == [[0, 1]] * 3 and pol.batch_calls[3] == [0, 1]  # env 0 runs episode 2
    assert sum(len(c) for c in pol.batch_calls) == 3 + 4 + 5
    for e in envs:
        e.close()


def test_an_episode_decides_its_queries_and_what_a_finished_skill_means(one_leg_env):
    """The Episode contract the hierarchy and the planner benchmark use: queries chosen one by one
    from the observation, a per-query budget, and end_skill able to end the episode."""
    spec = one_leg_env.furniture

    class TwoTries:
        def begin(self, slot, env, policies):
            self.log, self.n = [], 0
            obs, _ = env.reset(seed=0)
            return obs

        def next_query(self, obs):
            return Query(Skill.STABILIZE, spec.part_id(spec.base), NO_CONTACT) if self.n < 2 else None

        def budget(self, q):
            return 2 + 2 * self.n

        def after_step(self, env, obs, q, k):
            self.log.append(("step", k)) if k == 1 else None

        def end_skill(self, out, env, obs):
            self.log.append((out.skill, out.steps))
            self.n += 1
            return obs, True

        def finish(self, env, obs, unstable, success):
            return self.log

    (log,) = run_episodes([one_leg_env], PolicyBatch.of(_Hold()), [TwoTries()])
    assert log == [("step", 1), ("stabilize", 2), ("step", 1), ("stabilize", 4)]
