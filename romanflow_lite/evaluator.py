"""The evaluator: rollouts on held-out layouts, reuse across notebooks, env pools, the
evaluation log and the merged results file of one notebook.

    evaluator = Evaluator(folder)                       # folder: a RunFolder (run_folder.py)
    evaluator.evaluate_model(name, series.NF_IQL, model, temperature, seed,
                             source=(checkpoint, "flow"))  # counts, reused if 03 already rolled it
    results = evaluator.save_results()                  # merged into results/<key>_results.json

Counts go into the results schema of `base/results.py`; the evaluator never makes a dataset
(the run folder refuses a missing one, naming notebook 00).
"""
from __future__ import annotations

import hashlib
import json

from . import il, series
from .base import results as res
from .base.files import locked, read_json, sha256_file, write_json
from .config import EvalConfig
from .run_folder import RunFolder
from .sim import rollout


class Evaluator:
    """One notebook's evaluations: `results` and `eval_log` until `save_results` writes them."""

    def __init__(self, folder: RunFolder):
        self.folder = folder
        self.results: dict = {}
        self.eval_log: list[dict] = []
        self._pools: dict[str, dict] = {}
        path = self.results_path
        self.earlier = res.load_results(path) if path.exists() else {}  # for skip_evaluated

    @property
    def results_path(self):
        return self.folder.paths.results / self.folder.notebook.results_file("results")

    def evaluate_model(self, name: str, method: str, model, temperature: float, seed: int,
                       source: tuple | None = None, **log) -> dict:
        """`evaluate` of a trained policy sampled at `temperature` with seed `seed`."""
        return self.evaluate(name, method, il.policy_fn(model, temperature, seed), seed,
                             temperature=temperature, source=source, **log)

    def evaluate(self, name: str, method: str, policy: rollout.Policy, seed: int,
                 chunk: int | None = None, source: tuple | None = None, **log) -> dict:
        """Roll `policy` out on dataset `name`'s tasks, on held-out layouts; add the counts to
        `self.results` under (benchmark, method, seed) and return them. With the run option
        skip_evaluated, counts already in the results file are kept instead.

        source: (checkpoint file, which policy in it) when `policy` is exactly that file's
        policy. The evaluation is then keyed (`policy_key`) and, if an earlier notebook of this
        run already evaluated the same key (same file bytes, policy, temperature, seed, layouts),
        its counts are reused instead of rolling out again."""
        if method in series.PLACEHOLDERS:  # the report resolves these; no results row is named so
            raise ValueError(f"evaluate: {method!r} is a report placeholder, not a method label; name the "
                             "row it stands for (e.g. series.one_step_at(T))")
        folder = self.folder
        record = folder.record(name)
        tasks = folder.dataset(name).tasks
        chunk = record.chunk if chunk is None else chunk
        earlier = self.earlier.get(record.name, {}).get(method, {}).get(str(seed), {})
        if folder.options.skip_evaluated and set(tasks) <= set(earlier):
            counts = {t: earlier[t] for t in tasks}
            print(f"{name} {method} seed {seed}: kept from an earlier run (skip_evaluated)")
        else:  # the checkpoint is hashed only when the row is not kept
            key = None if source is None else self.policy_key(name, source, seed, chunk, log.get("temperature"))
            reused = None if key is None else self.reusable(name, key)
            if reused is not None:
                counts, origin = reused
                cost = dict(env_steps=0, wall_s=0.0, reused_from=origin)
                how = (f"the same policy's evaluation in {origin} (same checkpoint, temperature, seed "
                       "and layouts), reused")
            else:
                counts, cost = self._roll_out(name, tasks, policy, seed, chunk)
                how = f"in {cost['wall_s']:.0f} s"
            s, n = (sum(c[k] for c in counts.values()) for k in ("successes", "episodes"))
            keyed = {} if key is None else {"policy_key": key}
            outcomes = cost.pop("outcomes", None)  # last: the log's per-episode record
            self.eval_log.append(dict(dataset=name, method=method, seed=seed, successes=s, episodes=n,
                                      **cost, **keyed, **log,
                                      **({} if outcomes is None else {"outcomes": outcomes})))
            print(f"{name} {method} seed {seed}: {s}/{n} {how}")
        res.add_result(self.results, record.name, method, seed, counts)
        return counts

    def _roll_out(self, name, tasks, policy, seed, chunk) -> tuple[dict, dict]:
        from .sim.env_processes import eval_workers

        cfg = self.folder.config(EvalConfig, name)
        if name not in self._pools:  # the envs step in worker processes; the counts are the same
            n_envs = len(tasks) * rollout.envs_per_task(len(tasks), cfg.episodes_per_task, cfg.max_envs)
            self._pools[name] = rollout.make_env_pool(tasks, cfg.episodes_per_task, cfg.max_envs,
                                                      workers=eval_workers(n_envs))
        try:
            run = rollout.evaluate(policy, tasks, cfg.episodes_per_task, seed=seed, chunk=chunk,
                                   max_envs=cfg.max_envs, envs=self._pools[name], max_steps=cfg.max_steps)
        except BaseException:  # a policy error or Ctrl-C mid-episode: the next call builds fresh envs
            self.release(name)
            raise
        return run.counts, dict(env_steps=run.env_steps, wall_s=run.wall_s, outcomes=rollout.outcomes(run))

    def policy_key(self, name: str, source: tuple, seed: int, chunk: int, temperature) -> str:
        """What fixes an evaluation's counts, hashed: the checkpoint's bytes and which policy in it
        (source = (path, part)), the sampling temperature and seed, the dataset's layouts and the
        envs stepped together."""
        path, part = source
        cfg = self.folder.config(EvalConfig, name)
        what = dict(file_sha256=sha256_file(path), part=str(part), dataset=name, scale=self.folder.scale,
                    seed=int(seed), chunk=int(chunk), temperature=temperature,
                    episodes_per_task=cfg.episodes_per_task, max_steps=cfg.max_steps,
                    max_envs=cfg.max_envs,  # kept although keyed noise makes episodes batch-free
                    noise="episode")  # noise.EpisodeNoise: keys of an earlier batch-wide draw never match
        return hashlib.sha256(json.dumps(what, sort_keys=True).encode()).hexdigest()[:20]

    def reusable(self, name: str, key: str) -> tuple[dict, str] | None:
        """(counts, results file) of an evaluation with policy key `key` in this run's results
        folder, or None. Only a row whose latest evaluation has that key counts: a row evaluated
        again later (another checkpoint, same method and seed) holds other counts."""
        tasks = self.folder.dataset(name).tasks
        found = []  # (a reuse itself?, log file, its entries, the hit): first rollouts sort first
        for log_path in sorted(self.folder.paths.results.glob("*_eval_log.json")):
            entries = [e for e in read_json(log_path) if e.get("dataset") == name]
            hits = [e for e in entries if e.get("policy_key") == key]
            if hits:
                found.append(("reused_from" in hits[-1], log_path, entries, hits[-1]))
        for _, log_path, entries, hit in sorted(found, key=lambda f: f[0]):
            latest = [e for e in entries if (e.get("method"), e.get("seed")) == (hit["method"], hit["seed"])][-1]
            results_path = log_path.with_name(log_path.name.replace("_eval_log.json", "_results.json"))
            if latest is not hit or not results_path.exists():
                continue
            row = res.load_results(results_path).get(self.folder.record(name).name, {}).get(
                hit["method"], {}).get(str(hit["seed"]), {})
            if set(tasks) <= set(row):
                return {t: dict(row[t]) for t in tasks}, results_path.name
        return None

    def release(self, name: str) -> None:
        """Close dataset `name`'s evaluation envs (robosuite envs hold a simulator each) and the
        worker processes that hold them."""
        if name in self._pools:
            rollout.close_pool(self._pools.pop(name))

    def save_results(self) -> dict:
        """Merge `self.results` into the notebook's results file (a row evaluated again replaces
        its counts; rows of other runs, e.g. other seeds, stay), append the evaluation log
        beside it, and return the merged results."""
        path = self.results_path
        log_path = self.folder.paths.results / self.folder.notebook.results_file("eval_log")
        with locked(path):  # other jobs of this notebook may merge theirs at the same time
            merged = res.load_results(path) if path.exists() else {}
            for b, methods in self.results.items():
                for m, per_seed in methods.items():
                    for s, counts in per_seed.items():
                        res.add_result(merged, b, m, int(s), counts)
            res.save_results(path, merged)
            write_json(log_path, (read_json(log_path) if log_path.exists() else []) + self.eval_log)
        self.eval_log = []
        return merged
