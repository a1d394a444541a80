"""Thin command-line front ends over core functions (``cbp-prio select``), registered in `cbp_prio.cli`."""
