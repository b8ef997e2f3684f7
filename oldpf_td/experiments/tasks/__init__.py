"""The paper's tasks, one folder each with every part of it; :mod:`oldpf_td.experiments.registry`
registers them."""
