"""Benchmarks (experiments layer): `mi` (``cbp-prio bench-mi``), `select` (``cbp-prio bench-select``) and
`fuzz` (``cbp-prio fuzz``, the reliability run of random and adversarial scenes).

They import the core (runtime, selection, interactivity) and synthetic scenes, never torch: the
torch-eager side of ``bench-select`` lives in ``export/torch_eager.py`` and is loaded only when used.
"""
