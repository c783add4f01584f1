"""The results report: the stage results files -> tables shaped like the paper's, the paired
differences behind its claims, per-notebook costs, and a run compared with the reference run.

    run = load_run("runs/lite")                 # results/*_results.json, *_summary.json, timings.json
    print(success_table(run, "metaworld"))      # the paper's Table 1 shape, the paper's rows beside
    print(success_table(run, "robosuite"))      # Table 4 shape: mean and spread over seeds
    print(claims_table(run, "metaworld"))       # NF-IQL - IL, One-Step / NF-IQL, paired by seed
    print(comparison_table(compare_reference(run, load_reference("lite"))))

Everything here is a function of the files the stages wrote (nothing is re-evaluated), so notebook
07 and the README's Results section (`python -m romanflow_lite.tools.report readme`) print the
same numbers from the same files. The rows and claims are declared in `series.py`; the statistics
are those of `base/results.py`: cells pool the seeds' episodes with Wilson 95% intervals (the mean
over groups: a normal interval), differences are paired by seed (same held-out layouts, same
sampling seed) with a Student-t interval.

    paper      the paper's Table 1 and Table 4 rows, protocols, and the setting behind each
    load       a run folder's files, and which notebook writes a missing one
    rows       `series.ROWS` found in a run, placeholders resolved, per-column summaries
    markdown   cells and tables
    tables     the success tables and their notes
    paired     the claims (`series.CLAIMS`), paired by seed, beside the paper's values
    figure     the success table as bars, the paper's values as markers
    costs      notebook wall times and memory, time per action chunk
    compare    a run against the reference, cell by cell
    reference  the committed reference folder: copying a run there, its provenance
    document   the whole markdown report of one run
    findings   what the reference found, and why: its paragraphs, from its files and probes
    readme     the README's generated Results section
    cli        the command line (`python -m romanflow_lite.tools.report --help`)

`python -m romanflow_lite.tools.report reference --run-dir runs/lite` copies a finished run into
`data/reference/<scale>/<benchmarks>/`, replacing the parts that share a benchmark with it, and
regenerates the README section; a test checks that the committed README says what
`readme_section()` makes of the committed files.
"""
from .paired import claims, claims_table
from .cli import main
from .compare import compare_reference, compare_runs, comparison_table
from .costs import LATENCY_POLICIES, latency_table, timings_note, timings_table
from .document import run_report
from .figure import paper_figure
from .findings import (PROBES_FILE, findings_bars, findings_paragraph, findings_section, findings_table, load_probes,
                       probe_of, show_stage_findings, stage_findings, stage_findings_figure)
from .load import STAGE_FILES, benchmarks_of, load_run, missing_stages, run_scale
from .markdown import pct
from .paper import PAPER_PROTOCOL, PAPER_SETTING, PAPER_TABLE1, PAPER_TABLE4, paper_caveat, paper_claim, paper_rows
from .readme import BEGIN, END, README, empty_section, readme_section, replace_section, update_readme
from .reference import (REFERENCE_GLOBS, REFERENCE_ROOT, check_complete, git_state, load_reference, machine,
                        options_line, part_name, provenance_line, reference_dir, reference_parts,
                        reference_scales, run_options, save_reference)
from .rows import absent_rows, column_se, columns_of, find_row, hubl_main_method, table_rows
from .tables import success_table, table_notes

__all__ = [
    "BEGIN", "END", "LATENCY_POLICIES", "PAPER_PROTOCOL", "PAPER_SETTING", "PAPER_TABLE1", "PAPER_TABLE4",
    "PROBES_FILE", "README", "REFERENCE_GLOBS", "REFERENCE_ROOT", "STAGE_FILES",
    "absent_rows", "benchmarks_of", "check_complete", "claims", "claims_table", "column_se", "columns_of",
    "compare_reference", "compare_runs", "comparison_table", "empty_section", "find_row",
    "findings_bars", "findings_paragraph", "findings_section", "findings_table", "git_state",
    "hubl_main_method", "latency_table", "load_probes", "load_reference", "load_run", "machine", "main",
    "missing_stages", "options_line", "paper_caveat", "paper_claim", "paper_figure", "paper_rows", "part_name",
    "pct", "probe_of", "provenance_line",
    "readme_section", "reference_dir", "reference_parts", "reference_scales", "replace_section",
    "run_options", "run_report", "run_scale", "save_reference", "show_stage_findings", "stage_findings",
    "stage_findings_figure", "success_table",
    "table_notes", "table_rows", "timings_note", "timings_table", "update_readme",
]
