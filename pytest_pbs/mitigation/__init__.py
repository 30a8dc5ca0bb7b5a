"""Mitigation (docs/method.md §5): collect demonstrations in the blind spot, LoRA fine-tune.

Heavy dependencies (torch, lerobot, peft) are imported inside the functions that need them.
"""
