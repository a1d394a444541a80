"""Causal ground truth from counterfactual simulation: labels (`labels`) and the benchmark (`bench`)."""
