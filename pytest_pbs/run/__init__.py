"""The worker side: what runs a cell's rollouts, in a pytest worker or a Ray actor.

``cell`` (the ``pbs_cell`` fixture's object), ``scene_defaults`` (what ``pbs_cell.run``
takes from its scene), ``rollout`` (``run_rollouts`` and the per-process ``FactoryCache``),
``lockstep`` (the slot loop that steps scenes and a policy in lockstep, seeds included),
``jobs`` (what a rollout is given and gives back), ``executors`` (who runs them),
``journal`` (every rollout appended as it ends; ``journal_files`` reads them back,
``lineage`` names the run a resume continues), ``deadline`` (the per-call time limit).
Nothing here imports pytest.
"""
