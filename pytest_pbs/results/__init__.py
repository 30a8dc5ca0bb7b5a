"""The session end: payloads in, verdicts and report files out, with no simulator or policy.

``session`` (the controller's payloads by test, finished one test at a time), ``evaluation``
(pure: payloads -> statistics, gate, verdict), ``emit`` (the files), ``early_stop`` (decisions
between stages of one run), ``stages`` (strategies across runs), ``store`` (the ``.pbs/`` run
store). Nothing here imports pytest, the simulators, the policies or the worker side.
"""
