"""The series manifest: what each notebook writes, under which names, and what it reads.

Everything that names a notebook's files or rows derives from here: the pipeline's outputs and
inputs (its skip decision), the run folder's checkpoint names, the report's rows and claims, the
latency benchmark's loader and the notebooks themselves. A new row or a renamed checkpoint is one
edit in this file; `tests/test_series.py` fails on a checkpoint stem or method label written out
anywhere else.

    results/<results>_results.json   per-task success counts (base/results.py's schema)
    results/<results>_summary.json   the notebook's own numbers (losses, ratios, settings)
    results/<results>_eval_log.json  one entry per evaluation (cost, policy key, temperature)
    checkpoints/<stem>_<dataset>[_s<seed>].pt
"""
from __future__ import annotations

from dataclasses import dataclass, field

# ----------------------------------------------------------------------------- checkpoint stems

TOY_FLOW = "01_toy_flow"
IL_FLOW = "02_il_flow"            # the AR-NF of Stage I (eq. 6), per dataset and stage seed
IL_BC = "02_il_bc"                # the Gaussian-MLP BC baseline
NFIQL = "03_nfiql"                # Stage II: the AR-NF actor and its critics, per stage seed
CONTROL = "03_control"            # the plain-NLL control: the same extra steps without critics
FILTERED_BC = "03_filtered_bc"    # Gaussian BC on the successful episodes only
FILTERED_FLOW = "03_filtered_flow"  # the AR-NF trained by NLL (eq. 6) on the successful episodes only
NFIQL_HUBL = "04_nfiql_hubl"      # NF-IQL with HUBL-relabeled targets (eq. 18-21), per alpha
STUDENT = "05_student"            # Stage III: the one-step student (eq. 14-17)
STUDENT_NO_STATE = "05_nostate"   # ablations of the student
STUDENT_NO_PRIOR = "05_noprior"
STUDENT_NO_DENOISE = "05_nodenoise"

# ----------------------------------------------------------------------------- method labels

EXPERT = "scripted expert"
BC = "BC (Gaussian MLP)"
IL = "RoMAN-Flow IL"
FILTERED = "filtered BC (Gaussian MLP)"
FILTERED_FLOW_ROW = "filtered AR-NF (NLL on successful episodes)"
GAUSSIAN_IQL = "IQL (Gaussian MLP)"
NF_IQL = "RoMAN-Flow NF-IQL"
CONTROL_ROW = "AR-NF plain NLL, same extra steps (control)"
NO_HUBL = "RoMAN-Flow NF-IQL (no HUBL)"
ONE_STEP_Z0 = "One-Step, z = 0"    # notebook 05's second row: the student at z = 0
ONE_STEP_Z0_BEFORE = "RoMAN-Flow One-Step"  # that row's label in results written when z = 0 was the main row
ONE_STEP_NO_STATE = "One-Step, no state alignment (lambda_s 0)"
ONE_STEP_NO_PRIOR = "One-Step, no prior branch (lambda_p 0)"
ONE_STEP_NO_DENOISE = "One-Step, no denoising (a-hat -> h^0)"


def with_beta(label: str, beta: float | None) -> str:
    """An actor's row at a beta other than the preset's (notebook 03's `beta` parameter)."""
    return label if beta is None else f"{label}, beta {beta:g}"


def hubl_row(alpha: float) -> str:
    """Notebook 04's row of NF-IQL trained with HUBL strength alpha (alpha 0: plain targets)."""
    return NO_HUBL if alpha == 0 else f"{NF_IQL} + HUBL, alpha {alpha:g}"


def one_step_at(temperature: float, ablation: str | None = None) -> str:
    """Notebook 05's main row, the student sampled with z ~ N(0, T^2 I) at its teacher's T (the
    paper names no temperature for the student: this is the project's choice); with `ablation`
    (e.g. ONE_STEP_NO_STATE), that ablation's row at T."""
    return f"{ablation or 'One-Step'}, T={temperature:g}"


def jacobi_row(sweeps: int) -> str:
    """Notebook 05's row of the NF-IQL teacher decoded by `sweeps` Jacobi sweeps per block
    (jacobi.JacobiPolicy), sampled at the teacher's temperature."""
    return f"NF-IQL, Jacobi decoder k={sweeps}"


# ----------------------------------------------------------------------------- what a seed is

# A results row holds one entry per seed, and a seed means one of three things:
# - TRAINING: each seed trained its own network (and sampled with it): every trained row. IL,
#   BC and the filtered baselines of stage seed s are trained with seed s, and NF-IQL of seed s
#   starts from IL of seed s, so a paired difference compares two trainings per seed;
# - SAMPLING: one network trained once, evaluated with several sampling seeds;
# - DETERMINISTIC: one run of a policy that acts without noise and was not trained per seed
#   (the scripted expert): another seed replays the same episodes, so the row is one run.
# Runs made before 02 trained per seed (their il summary records no "per_seed_training") trained
# IL and the filtered AR-NF once (sampling seeds) and BC and filtered BC once (one run each).
TRAINING, SAMPLING, DETERMINISTIC = "training", "sampling", "deterministic"
_ONE_RUN = (EXPERT,)
_TRAINED_ONCE_SAMPLED = (IL, FILTERED_FLOW_ROW)   # runs without per-seed training
_TRAINED_ONCE_DETERMINISTIC = (EXPERT, BC, FILTERED)


def seed_kind(label: str, per_seed_training: bool = True) -> str:
    """What the seeds of results row `label` count (TRAINING, SAMPLING or DETERMINISTIC) in a
    run whose notebook 02 trained per stage seed (`per_seed_training`, the current series) or
    once (runs made before it did)."""
    if per_seed_training:
        return DETERMINISTIC if label in _ONE_RUN else TRAINING
    if label in _TRAINED_ONCE_DETERMINISTIC:
        return DETERMINISTIC
    return SAMPLING if label in _TRAINED_ONCE_SAMPLED else TRAINING


def runs_cell(label: str, seeds: str, per_seed_training: bool = True) -> str:
    """A table's cell saying what the row's `seeds` (a count, or "lo-hi") are."""
    kind = seed_kind(label, per_seed_training)
    if kind == DETERMINISTIC:
        return "1 run (deterministic)"
    if kind == SAMPLING:
        return f"1 training x {seeds} sampling"
    return f"{seeds} training"


# ----------------------------------------------------------------------------- the notebooks

@dataclass(frozen=True)
class Notebook:
    """One notebook of the series. Paths are templates over {run_dir}, {data_dir}, {scale}; a
    glob must match at least one file."""

    number: str
    name: str
    results: str | None = None                  # the <results>_results.json / _summary.json key
    tables: str | None = None                   # tables/<tables>_<benchmark>.md
    checkpoints: tuple[str, ...] = ()           # the stems it trains
    reads: tuple[str, ...] = ()                 # stems of other notebooks' checkpoints it loads
    reads_results: tuple[str, ...] = ()         # results keys of other notebooks whose counts it reads
    reads_data: bool = False                    # notebook 00's datasets
    outputs: tuple[str, ...] = ()               # other files it writes that mark it done
    reads_files: tuple[str, ...] = ()           # other files of other notebooks it reads
    times_code: bool = False                    # its tables are wall-clock timings: it runs alone
    # on a cluster (tools/pipeline/slurm.py): one job per dataset and stage seed, then the whole
    # notebook once, which reuses their checkpoints and rows and writes the tables
    split: bool = False

    def results_file(self, kind: str = "results") -> str:
        """results/<key>_<kind>.json, kind one of results, summary, eval_log."""
        if self.results is None:
            raise ValueError(f"notebook {self.name} writes no results file")
        return f"{self.results}_{kind}.json"

    @property
    def declared_outputs(self) -> list[str]:
        files = [f"{{run_dir}}/results/{self.results_file(k)}" for k in ("results", "summary")] \
            if self.results else []
        marks = [f"{{run_dir}}/checkpoints/{s}_*.pt" for s in self.checkpoints if s in MARKS_DONE]
        return list(self.outputs) + files + marks

    @property
    def declared_inputs(self) -> list[str]:
        data = list(DATASETS) if self.reads_data else []
        ckpts = [f"{{run_dir}}/checkpoints/{s}_*.pt" for s in self.reads]
        res = [f"{{run_dir}}/results/{r}_results.json" for r in self.reads_results]
        return data + ckpts + res + list(self.reads_files)


DATASETS = ("{data_dir}/{scale}/metaworld_mt50.hdf5", "{data_dir}/{scale}/robosuite_*.hdf5")
MARKS_DONE = {STUDENT}  # checkpoints that are part of a notebook's declared outputs

SERIES = (
    Notebook("00", "00_offline_data", outputs=DATASETS + ("{run_dir}/tables/00_dataset_summary.csv",)),
    Notebook("01", "01_arnf_likelihood", checkpoints=(TOY_FLOW,),
             outputs=(f"{{run_dir}}/checkpoints/{TOY_FLOW}.pt", "{run_dir}/tables/01_inverse_timing.csv"),
             times_code=True),
    Notebook("02", "02_imitation_learning", results="il", tables="02_il", checkpoints=(IL_FLOW, IL_BC), reads_data=True,
             split=True),
    Notebook("03", "03_nfiql", results="nfiql", tables="03_nfiql",
             checkpoints=(NFIQL, CONTROL, FILTERED_BC, FILTERED_FLOW),
             reads=("02_il",), reads_data=True, split=True),
    # 04: its row at the benchmark's own HUBL strength is 03's NF-IQL run, loaded
    Notebook("04", "04_hubl", results="hubl", tables="04_hubl", checkpoints=(NFIQL_HUBL,),
             reads=("02_il", FILTERED_BC, NFIQL), reads_data=True, split=True),
    Notebook("05", "05_distillation", results="distill", tables="05_distill",
             checkpoints=(STUDENT, STUDENT_NO_STATE, STUDENT_NO_PRIOR, STUDENT_NO_DENOISE),
             reads=(IL_FLOW, NFIQL), reads_data=True, split=True),
    # 06: the timed checkpoints, and the success rates of its speed-performance figure
    Notebook("06", "06_latency", reads=(IL_BC, NFIQL, STUDENT),
             reads_results=("il", "nfiql", "distill"), times_code=True,
             outputs=("{run_dir}/results/latency.json", "{run_dir}/figures/06_speed_performance.png")),
    # 07: the stages' results and summaries (its tables), 06's latency, and the policies it films
    Notebook("07", "07_report", reads=(IL_FLOW, NFIQL, STUDENT), reads_data=True,
             reads_files=("{run_dir}/results/*_results.json", "{run_dir}/results/*_summary.json",
                          "{run_dir}/results/latency.json", "{run_dir}/figures/06_speed_performance.png"),
             outputs=("{run_dir}/tables/07_report.md", "{run_dir}/videos/07_*.mp4")),
)
BY_NUMBER = {nb.number: nb for nb in SERIES}
BY_RESULTS = {nb.results: nb for nb in SERIES if nb.results}


def notebook(number: str) -> Notebook:
    try:
        return BY_NUMBER[str(number).zfill(2)]
    except KeyError:
        raise ValueError(f"no notebook {number!r} in the series; it has {sorted(BY_NUMBER)}") from None


def maker_of(stem: str) -> Notebook:
    """The notebook that trains checkpoints named `stem` (for "run notebook NN first")."""
    for nb in SERIES:
        if stem in nb.checkpoints or any(s.startswith(stem) for s in nb.checkpoints):
            return nb
    raise ValueError(f"no notebook of the series trains checkpoints named {stem!r}")


def checkpoint_name(stem: str, dataset: str, seed: int | None = None, tag: str = "") -> str:
    """<stem>_<dataset with / as _>[_s<seed>]<tag>.pt"""
    suffix = "" if seed is None else f"_s{seed}"
    return f"{stem}_{dataset.replace('/', '_')}{suffix}{tag}.pt"


# ----------------------------------------------------------------------------- the report's rows

# placeholders the report resolves per benchmark from the notebook's summary
HUBL_MAIN = "<NF-IQL + HUBL at notebook 04's main alpha>"
ONE_STEP = "<One-Step at the teacher's sampling temperature>"  # notebook 05's main row
PLACEHOLDERS = (HUBL_MAIN, ONE_STEP)


@dataclass(frozen=True)
class Row:
    """A report row: its label and where its counts live, best source first (the first results
    file that has the method gives the row; later ones are fallbacks)."""

    label: str
    sources: tuple[tuple[str, str], ...]  # (results key, method label in that file)
    hubl: str | None = None  # a notebook-04 NF-IQL row: "none" (alpha 0) or "main" (its main alpha)


# Where a notebook evaluates a row on every stage seed, its file comes first: notebook 03
# evaluates IL on all seeds (02 on the first only). A row that is the same policy as an earlier
# one is left out by the report (notebook 04's no-HUBL row where 03's NF-IQL has alpha 0, its
# main-alpha row where that is 03's alpha).
ROWS = (
    Row("BC", (("il", BC), ("nfiql", BC))),
    Row("filtered BC", (("nfiql", FILTERED), ("hubl", FILTERED))),
    Row("filtered AR-NF", (("nfiql", FILTERED_FLOW_ROW),)),
    Row("Gaussian IQL", (("nfiql", GAUSSIAN_IQL),)),
    Row("IL", (("nfiql", IL), ("il", IL))),
    Row("NF-IQL", (("nfiql", NF_IQL),)),
    Row("NF-IQL, no HUBL", (("hubl", NO_HUBL),), hubl="none"),
    Row("NF-IQL + HUBL", (("hubl", HUBL_MAIN),), hubl="main"),
    Row("One-Step", (("distill", ONE_STEP),)),
    Row("One-Step, z = 0", (("distill", ONE_STEP_Z0), ("distill", ONE_STEP_Z0_BEFORE))),
)


@dataclass(frozen=True)
class Claim:
    """A paired comparison behind one of the paper's claims: a - b (difference) or a / b (ratio)
    of success, both rows from one results file (the same seeds and layouts), and the paper's
    rows it corresponds to (None: the paper has no such number)."""

    label: str
    file: str
    a: str
    b: str
    kind: str                      # "difference" or "ratio"
    paper: tuple[str, str] | None = field(default=None)
    summary: str | None = None     # the key under which the notebook's summary records it, per benchmark


CLAIMS = (
    Claim("NF-IQL - IL", "nfiql", NF_IQL, IL, "difference", ("NF-IQL", "IL"), "nfiql_minus_il"),
    Claim("NF-IQL + HUBL - IL", "hubl", HUBL_MAIN, IL, "difference"),
    Claim("One-Step - NF-IQL", "distill", ONE_STEP, NF_IQL, "difference", ("One-Step", "NF-IQL"),
          "one_step_at_t_minus_teacher"),
    Claim("One-Step / NF-IQL", "distill", ONE_STEP, NF_IQL, "ratio", ("One-Step", "NF-IQL"), "one_step_at_t_over_teacher"),
    # beyond the paper: how far HUBL leaves NF-IQL from filtered BC (notebook 04's question), and
    # the student at z = 0 instead of sampled at its teacher's temperature
    Claim("NF-IQL + HUBL - filtered BC", "hubl", HUBL_MAIN, FILTERED, "difference"),
    Claim("One-Step (z = 0) / NF-IQL", "distill", ONE_STEP_Z0, NF_IQL, "ratio"),
)

# notebook 02's two policies by kind (il.KINDS): checkpoint stem and row
IL_STEMS = {"flow": IL_FLOW, "bc": IL_BC}
IL_ROWS = {"flow": IL, "bc": BC}
CLAIM = {claim.label: claim for claim in CLAIMS}
