"""A run's ``log.jsonl``, read once and drawn: every objective's loss, the learning rates and the
closed-loop learning curve over optimizer steps. ``fnav-train plot`` writes the picture as
``RUN/plots/losses.png``; the run report (:mod:`fnav_train.report.run_page`) shows the same one."""

from __future__ import annotations

from pathlib import Path


def read_log(path: Path) -> tuple[list[dict], list[str]]:
    """The records of a ``log.jsonl``, one per step (sorted; a repeated step keeps its last line),
    and a note for each line that is not a record (e.g. cut off by a crash while writing)."""
    import json

    from fnav_train.run.model import RunError

    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise RunError(f"{path}: no such log; is {path.parent} a run directory? (a run writes it from its "
                       "first logged step)") from None
    by_step: dict[int, dict] = {}
    notes = []
    for number, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
            step = int(record["step"])
            float(record["loss"])
        except (ValueError, KeyError, TypeError):
            notes.append(f"{path}:{number}: not a log record, skipped: {line[:60]!r}")
            continue
        by_step[step] = record
    return [by_step[step] for step in sorted(by_step)], notes


def plot_log(records: list[dict], out: Path, title: str) -> None:
    """The losses and learning rates of ``records`` (log.jsonl lines) as a PNG at ``out``,
    written under a temporary name and renamed."""
    import math

    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    steps = [record["step"] for record in records]

    def series(get) -> list[float]:
        values = []
        for record in records:
            try:
                value = get(record)
            except (KeyError, TypeError):
                value = None
            values.append(math.nan if value is None else float(value))
        return values

    objectives = list(dict.fromkeys(name for record in records for name in record.get("losses", {})))
    groups = list(dict.fromkeys(name for record in records for name in record.get("lr", {})))
    losses = {"total": series(lambda record: record["loss"])}
    losses.update({name: series(lambda record, name=name: record["losses"][name]) for name in objectives})
    lrs = {name: series(lambda record, name=name: record["lr"][name]) for name in groups}

    evaluated = [record for record in records if record.get("closed_loop")]
    figure = Figure(figsize=(10, 10 if evaluated else 7.5), layout="constrained")
    FigureCanvasAgg(figure)
    if evaluated:
        top, bottom, curve = figure.subplots(3, 1, sharex=True, height_ratios=(2, 1, 1.3))
    else:
        top, bottom = figure.subplots(2, 1, sharex=True, height_ratios=(2, 1))
    marker = "o" if len(steps) <= 30 else None
    for name, values in losses.items():
        top.plot(steps, values, label=name, marker=marker, markersize=3,
                 linewidth=2.2 if name == "total" else 1.3, color="black" if name == "total" else None)
    finite = [v for values in losses.values() for v in values if not math.isnan(v)]
    if finite and min(finite) >= 0 and max(finite) > 0:
        # A zero (a step whose micro-batches had no sample for that objective) leaves a gap.
        top.set_yscale("log", nonpositive="mask")
    top.set_ylabel("loss (unweighted; total = weighted sum)")
    top.set_title(title)
    top.grid(True, which="both", alpha=0.3)
    top.legend(loc="best", fontsize="small")
    styles = ("-", "--", ":", "-.")  # groups often share an lr: keep overlapping lines visible
    for index, (name, values) in enumerate(lrs.items()):
        bottom.plot(steps, values, label=name, marker=marker, markersize=3, linestyle=styles[index % len(styles)],
                    linewidth=1.6)
    bottom.set_ylabel("learning rate")
    bottom.xaxis.set_major_locator(MaxNLocator(integer=True))
    bottom.ticklabel_format(axis="y", style="sci", scilimits=(-2, 3))
    bottom.grid(True, alpha=0.3)
    if lrs:
        bottom.legend(loc="best", fontsize="small")
    last = bottom
    if evaluated:  # the learning curve: closed loop in the world (eval.world), while training
        xs = [record["step"] for record in evaluated]
        first = evaluated[-1]["closed_loop"]
        for key, name in (("success", "SR"), ("spl", "SPL"), ("oracle_success", "OS")):
            curve.plot(xs, [100 * record["closed_loop"][key] for record in evaluated], marker="o", markersize=4,
                       label=name)
        curve.set_ylabel(f"closed loop (%), {first['episodes']} {first['split']} episodes")
        curve.set_ylim(0, 100)
        curve.grid(True, alpha=0.3)
        curve.legend(loc="best", fontsize="small")
        last = curve
    last.set_xlabel("optimizer step")

    from fnav_train.atomic import replace_file

    replace_file(out, lambda temporary: figure.savefig(temporary, format="png", dpi=110))
