"""Simulators and dataset generation: the benchmark records, MetaWorld MT50, robosuite
Lift/Can/Square, the scripted operators that generate the offline data, and the batched
rollout harness. Nothing here knows about the models."""
