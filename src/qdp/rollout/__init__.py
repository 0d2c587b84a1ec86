"""The one episode runner (:mod:`qdp.rollout.runner`): queries run until the policy says done or
the skill times out, then judged by the shared predicates.

It sits above ``sim`` and ``expert`` (it reads the assembly's predicates and draws the expert's
assembly orders) and below every room that runs episodes: demonstration collection (``data``),
the evaluation harness and on-policy collection (``evaluation``), the planner benchmark and the
hierarchy. It imports no policy and no perception: a policy reaches it as an object with
``act``/``done`` (or ``act_batch``).
"""
