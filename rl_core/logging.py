"""Host-side metric sinks: CSV and TensorBoard, written between compiled chunks.

The CSV is appended to and flushed after every row, so an interrupted run keeps what it logged;
on resume, rows past the resumed iteration are dropped so the file matches an uninterrupted run.
"""
from __future__ import annotations

import contextlib
import csv
import os
import zipfile
from typing import Iterator, Mapping


@contextlib.contextmanager
def atomic_path(path: str) -> Iterator[str]:
    """`with atomic_path(p) as tmp:` write the whole file to `tmp` (beside `p`, same extension);
    it replaces `p` only when the block finishes. A failed or killed write leaves the old `p` as it
    was, and no temporary file behind."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    root, ext = os.path.splitext(os.path.basename(path))
    tmp = os.path.join(folder, f".{root}.tmp{ext}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def read_metrics(path: str, upto: int | None = None) -> list[dict]:
    """The rows of a `MetricLogger` CSV as driver history rows: `{"iteration": step, name: value}`,
    each with only the metrics logged at that step (an empty cell is a metric not logged there),
    for the steps <= `upto` when given."""
    if not os.path.exists(path):
        return []
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    out = []
    for r in rows:
        step = int(float(r["step"]))
        if upto is not None and step > upto:
            continue
        out.append({"iteration": step, **{k: float(v) for k, v in r.items() if k != "step" and v not in ("", None)}})
    return out


METRICS_FILE = "metrics.csv"


class MetricLogger:
    """Append scalar metrics to `<dir>/metrics.csv` and a TensorBoard event file."""

    def __init__(self, directory: str, tensorboard: bool = True, resume_from: int | None = None):
        os.makedirs(directory, exist_ok=True)
        self.path = os.path.join(directory, METRICS_FILE)
        self._fields: list[str] | None = None
        if resume_from is not None and os.path.exists(self.path):
            self._truncate_after(resume_from)
        elif os.path.exists(self.path) and resume_from is None:
            os.replace(self.path, self.path + ".old")  # a fresh run never appends to an old one's file
        self._tb = None
        if tensorboard:
            from tensorboardX import SummaryWriter
            self._tb = SummaryWriter(os.path.join(directory, "tb"))

    def _truncate_after(self, step: int) -> None:
        with open(self.path, newline="") as f:
            rows = list(csv.DictReader(f))
        if not rows:
            return
        self._fields = list(rows[0].keys())
        self._replace_rows([r for r in rows if int(float(r["step"])) <= step])

    def _replace_rows(self, rows: list[dict]) -> None:
        """Atomically rewrite the CSV with the current header and `rows`."""
        with atomic_path(self.path) as tmp, open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self._fields)
            w.writeheader()
            w.writerows(rows)

    def log(self, step: int, metrics: Mapping[str, float]) -> None:
        row = {"step": step, **{k: float(v) for k, v in metrics.items()}}
        new_file = not os.path.exists(self.path)
        if self._fields is None:
            self._fields = list(row.keys())
        extra = [k for k in row if k not in self._fields]
        if extra:  # a metric appeared later (e.g. evaluation): widen the file
            self._fields += extra
            self._rewrite_header()
        with open(self.path, "a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self._fields)
            if new_file:
                w.writeheader()
            w.writerow(row)
        if self._tb is not None:
            for k, v in row.items():
                if k != "step":
                    self._tb.add_scalar(k, v, step)

    def _rewrite_header(self) -> None:
        if not os.path.exists(self.path):
            return
        with open(self.path, newline="") as f:
            self._replace_rows(list(csv.DictReader(f)))

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()


RUN_HISTORY_FILE = "run_history.npz"


def write_run_history(path: str, run_history: list[dict]) -> None:
    """A vmapped run's per-run chunk values (`driver.RunResult.run_history`: rows of {"iteration": i,
    name: array over runs}) to an .npz, atomically, for `read_run_history` after a resume: metric j's name is
    `names[j]`, its values over the rows that have it (an evaluation logs only some chunks) `v<j>`, and those
    rows' iterations `it<j>`. Plain arrays only, so it loads without pickle."""
    import numpy as np
    names = sorted({k for r in run_history for k in r if k != "iteration"})
    arrays = {"names": np.array(names, dtype=str)}
    for j, name in enumerate(names):
        rows = [r for r in run_history if name in r]
        arrays[f"it{j}"] = np.array([int(r["iteration"]) for r in rows], np.int64)
        arrays[f"v{j}"] = np.stack([np.asarray(r[name]) for r in rows])
    with atomic_path(path) as tmp:
        np.savez(tmp, **arrays)


def read_run_history(path: str, upto: int | None = None) -> list[dict]:
    """The rows `write_run_history` wrote, for the iterations <= `upto` when given; [] without a file. A file
    that is not one (cut short, or another's) is a ValueError naming it."""
    import numpy as np
    if not os.path.exists(path):
        return []
    rows: dict[int, dict] = {}
    try:
        with np.load(path, allow_pickle=False) as f:
            for j, name in enumerate(f["names"].tolist()):
                for it, v in zip(f[f"it{j}"].tolist(), f[f"v{j}"]):
                    if upto is None or it <= upto:
                        rows.setdefault(it, {"iteration": it})[name] = v
    except (OSError, ValueError, KeyError, zipfile.BadZipFile) as e:
        raise ValueError(f"{path} is not a readable per-run history ({e}); move it away to resume without the "
                         "per-run values of the chunks before the checkpoint") from e
    return [rows[it] for it in sorted(rows)]


def write_text(path: str, text: str) -> None:
    """Write `text` atomically (a temporary file beside it, then a rename), creating the folder: a
    reader, or a run killed mid-write, sees the old file or the new one, never half of one."""
    with atomic_path(path) as tmp, open(tmp, "w") as f:
        f.write(text)


def write_json(path: str, obj) -> None:
    """Write `obj` as JSON atomically (`write_text`), creating the folder."""
    import json
    write_text(path, json.dumps(obj, indent=2))


def save_figure(fig, path: str, dpi: int = 110) -> None:
    """`fig.savefig` atomically, as `write_text` does; the format comes from `path`'s extension."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi)


def plot_mean_se(ax, x, values, label: str) -> None:
    """One learning curve on a matplotlib axis: the mean over seeds of `values` ([points, seeds]) ±
    its standard error (std with ddof 1 over √seeds; no band for one seed)."""
    import numpy as np
    values = np.asarray(values, np.float64)
    mean = values.mean(1)
    se = values.std(1, ddof=1) / np.sqrt(values.shape[1]) if values.shape[1] > 1 else np.zeros_like(mean)
    ax.plot(x, mean, label=label)
    ax.fill_between(x, mean - se, mean + se, alpha=0.2)


_REQUIRED = object()


def read_json(path: str, default=_REQUIRED):
    """The JSON in `path`. A missing file gives `default` where one is passed (a first run, with
    nothing saved yet), and FileNotFoundError otherwise."""
    import json
    import os
    if default is not _REQUIRED and not os.path.exists(path):
        return default
    with open(path) as f:
        return json.load(f)


def merge_results(keyed_rows) -> dict:
    """Join result rows from several files: `keyed_rows` yields (key, row) pairs. A complete row
    replaces a partial one (`"partial": True`, written after each chunk by a run that may be cut
    off); otherwise the first row seen for a key stays."""
    out = {}
    for k, r in keyed_rows:
        if k not in out or out[k].get("partial", False) and not r.get("partial", False):
            out[k] = r
    return out


def process_age_s() -> float | None:
    """Seconds since this process started (Linux's /proc; None elsewhere): the interpreter's start-up,
    imports and set-up before a benchmark's clock starts, which a "solved in N minutes" target also counts
    (`experiments.goal_compare`, `experiments.bench.preference_bench`)."""
    try:
        with open("/proc/self/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()  # after the command name, which may hold spaces
        with open("/proc/uptime") as f:
            uptime = float(f.read().split()[0])
        return max(0.0, uptime - int(fields[19]) / os.sysconf("SC_CLK_TCK"))  # field 22: start time in ticks
    except (OSError, ValueError, IndexError, AttributeError):
        return None
