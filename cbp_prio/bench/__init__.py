"""Benchmarks (experiments layer): `mi` (``cbp-prio bench-mi``), `select` (``cbp-prio bench-select``) and
`fuzz` (``cbp-prio fuzz``, the reliability run of random and adversarial scenes).

They import the core (runtime, selection, interactivity) and synthetic scenes, never torch: the
torch-eager side of ``bench-select`` is a hook (``--torch-adapter MODULE``, by default the repository's
``export/torch_eager.py``), imported only when it runs and skipped where it cannot (`select.torch_side`).
"""
