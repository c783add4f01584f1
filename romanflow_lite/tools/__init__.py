"""Tooling around the method: atomic files, results statistics and tables, plots, the
advantage-weight widget, video, the papermill pipeline and the benchmarks."""
