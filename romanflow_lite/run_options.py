"""Run options: how a run is operated, not what it teaches.

Evaluate only some seeds, skip the baselines, keep rows already evaluated when resuming: the
pipeline sets them with `--option name=value`, and they reach the kernel as the ROMANFLOW_OPTIONS
environment variable, so the notebooks' parameters cells keep only what a student would change.
Each option is typed: a value of the wrong kind is refused when the run is requested.
"""
from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass, field

from .sim.benchmarks import BENCHMARKS, of_task

OPTIONS_ENV = "ROMANFLOW_OPTIONS"


def _option(default, kind: str, example: str):
    """A run option's field: `kind` is the JSON it takes ("bool", "ints", "names"), `example`
    a value that would be accepted, for the error message."""
    return field(default=default, metadata={"kind": kind, "example": example})


_KIND_WORDS = {"bool": "a JSON boolean (true or false)",
               "ints": "a JSON list of whole numbers >= 0",
               "names": "a JSON list of strings"}


@dataclass(frozen=True)
class RunOptions:
    """How a run is operated, not what it teaches (set with `pipeline --option name=value`)."""

    seeds: tuple | None = _option(None, "ints", "[0,1,2]")  # stage seeds to run; None: EvalConfig's (per benchmark)
    # a cluster job's share of a notebook: of the run's stage seeds, train and evaluate only these
    # (what belongs to the run's first seed, e.g. the expert row, stays with that seed's job)
    job_seeds: tuple | None = _option(None, "ints", "[1]")
    control_benchmarks: tuple = _option(("metaworld",), "names", '["metaworld"]')  # notebook 03: plain-NLL control
    control_seeds: tuple | None = _option(None, "ints", "[0]")  # ... and its seeds; None: all
    ablation_benchmarks: tuple | None = _option(None, "names", '["metaworld"]')  # notebook 05: the 3 ablation students; None: all
    baselines: bool = _option(True, "bool", "false")  # train and evaluate the baselines (off in a parallel run)
    skip_evaluated: bool = _option(False, "bool", "true")  # keep rows already in the results file (resume a run)
    tasks: tuple | None = _option(None, "names", '["lift","can"]')  # per-task benchmarks: these tasks only; None: all with data
    benchmarks: tuple | None = _option(None, "names", '["robosuite"]')  # these of a notebook's BENCHMARKS only; None: all

    @classmethod
    def from_env(cls) -> "RunOptions":
        text = os.environ.get(OPTIONS_ENV, "")
        try:
            values = json.loads(text) if text else {}
        except json.JSONDecodeError as e:
            raise ValueError(f"${OPTIONS_ENV} is not JSON ({e}): {text!r}") from None
        return cls.make(**values)

    @classmethod
    def make(cls, **values) -> "RunOptions":
        """Options from JSON values, each checked against its kind: a typo such as
        `skip_evaluated="no"` or `benchmarks="metaworld"` is refused here, at request time,
        not misread an hour into a run."""
        spec = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - set(spec))
        if unknown:
            raise ValueError(f"unknown run option(s) {unknown}; options are {sorted(spec)}")
        for name, value in values.items():
            _check_option(name, value, spec[name].metadata)
        tuples = {k: tuple(v) for k, v in values.items() if isinstance(v, list)}
        return cls(**{**values, **tuples})


def _check_option(name: str, value, meta) -> None:
    kind, example = meta["kind"], meta["example"]
    if kind == "bool":
        ok = isinstance(value, bool)
    elif value is None:  # null: the default of a list option (all seeds, all tasks)
        ok = True
    elif kind == "ints":
        ok = isinstance(value, (list, tuple)) and all(
            isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in value)
    else:
        ok = isinstance(value, (list, tuple)) and all(isinstance(v, str) for v in value)
    problem = None if ok else _KIND_WORDS[kind]
    if ok and value and name.endswith("benchmarks"):
        problem = next((f"one of {sorted(BENCHMARKS)}" for v in value if v not in BENCHMARKS), None)
    if ok and value and name == "tasks":
        for task in value:
            try:
                of_task(task)
            except ValueError as e:
                problem = f"known task names ({e})"
                break
    if problem:
        raise ValueError(f"run option {name}={json.dumps(value)}: expected {problem}, "
                         f"e.g. --option {name}={example}")
