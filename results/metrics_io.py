"""The one reader of run metrics for the scripts in results/: a run folder's metrics.jsonl,
or metrics.jsonl.gz as committed results keep it (the Rust side's twin is
fairgne_learner::run::read_metrics_file)."""
import gzip
import json
import pathlib


def metrics_path(run):
    """The metrics file of a run folder, plain or gzipped; None for neither."""
    run = pathlib.Path(run)
    for name in ("metrics.jsonl", "metrics.jsonl.gz"):
        if (run / name).is_file():
            return run / name
    return None


def read_metrics(run):
    """Every evaluation of a run folder (or of a metrics file), in order."""
    p = pathlib.Path(run)
    p = p if p.is_file() else metrics_path(p)
    opener = gzip.open if p.suffix == ".gz" else open
    with opener(p, "rt") as f:
        return [json.loads(l) for l in f if l.strip()]
