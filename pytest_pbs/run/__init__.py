"""The worker side: what runs a cell's rollouts, in a pytest worker or a Ray actor.

``cell`` (the ``pbs_cell`` fixture's object), ``rollout`` (``run_rollouts`` and the
per-process ``FactoryCache``), ``lockstep`` (the slot loop that steps scenes and a policy in
lockstep, seeds included), ``jobs`` (what a rollout is given and gives back), ``executors``
(who runs them), ``journal`` (every rollout appended as it ends), ``deadline`` (the per-call
time limit). Nothing here imports pytest.
"""
