"""Benchmarks (experiments layer): `mi` (``cbp-prio bench-mi``) and `select` (``cbp-prio bench-select``).

They import the core (runtime, selection, interactivity) and synthetic scenes, never torch: the
torch-eager side of ``bench-select`` lives in ``export/torch_eager.py`` and is loaded only when used.
"""
