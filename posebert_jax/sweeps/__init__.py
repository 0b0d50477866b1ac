"""Studies of configurations (`experiments/*.py`): running their points, searching, aggregating.

    studies    a study file: loading it, naming its points, their `--set` strings and commands
    runner     each unfinished point in its own worker process, `jobs` at a time or vmapped groups
    worker     that process (`python -m posebert_jax.sweeps.worker`): train, score, write the result
    results    what a point's work dir holds: scores, sweep_result.json, its metric rows
    search     Optuna search over a study's SEARCH space
    aggregate  the results table (markdown, CSV) and plot
    cli        `posebert-jax sweep`
"""
# worker is left out on purpose: `python -m posebert_jax.sweeps.worker` must find it not yet
# imported by this package (else runpy warns and runs a second copy)
from posebert_jax.sweeps.aggregate import collect_results, format_markdown, plot_axis, write_tables
from posebert_jax.sweeps.results import LOG_FILE, RESULT_FILE, score_workdir, trained_to_the_end
from posebert_jax.sweeps.runner import (PointStatus, run_study, run_study_vmapped, stale_reason,
                                        vmap_groups)
from posebert_jax.sweeps.search import make_storage, search, search_summary
from posebert_jax.sweeps.studies import (Study, StudyError, check_points, load_study,
                                         override_strings, point_name, point_overrides,
                                         train_command)

__all__ = ["LOG_FILE", "RESULT_FILE", "PointStatus", "Study", "StudyError", "check_points",
           "collect_results", "format_markdown", "load_study", "make_storage", "override_strings",
           "plot_axis", "point_name", "point_overrides", "run_study", "run_study_vmapped",
           "score_workdir", "search", "search_summary", "stale_reason", "train_command",
           "trained_to_the_end", "vmap_groups", "write_tables"]
