"""The worker side: what runs a cell's rollouts, in a pytest worker or a Ray actor.

``cell`` (the ``pbs_cell`` fixture's object), ``rollout`` (scenes and policies stepped in
lockstep), ``executors`` (who runs them), ``journal`` (every rollout appended as it ends),
``deadline`` (the per-call time limit). Nothing here imports pytest.
"""
