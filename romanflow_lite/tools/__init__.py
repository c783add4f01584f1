"""The top floor: the papermill pipeline, the results report, the benchmarks, the latency
harness, plots, the advantage-weight widget and videos. Nothing below imports from here."""
