"""Pure core of pytest-pbs: grid, seeding, records, statistics, search.

Nothing in this package imports pytest, a simulator, torch or peft.
"""
