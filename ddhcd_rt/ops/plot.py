"""``ddhcd plot``: a recorded run (any log python-can reads: .asc, .blf, .log / candump -L
text, .csv; .mf4 with asammdf installed) decoded by the DBC into one figure: position and
reference, the tracking error, the pressures, and what the rig applied with the
controller's state, over time. The frames go through the live view's decoder
(``ops.live.LiveDecoder``), so a plot shows what ``ddhcd live`` would have shown."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

import can

from ddhcd_rt.core.errors import UsageError
from ddhcd_rt.ops.live import LiveDecoder
from ddhcd_rt.wire import protocol as proto

SOURCE_Y = {"none": -1, "fresh": 0, "planned": 1, "idled": 2}  # none: before any command


def read_run(path: str | Path) -> dict[str, list[tuple[float, dict[str, Any]]]]:
    """Every topic the live view publishes, from the log at ``path``: topic -> [(time s
    from the first frame, message)]. Frames that do not decode are counted under
    ``/ddhcd/rejected``, as live."""
    series: dict[str, list[tuple[int, dict[str, Any]]]] = defaultdict(list)
    dec = LiveDecoder(lambda topic, msg, t_ns: series[topic].append((t_ns, dict(msg))))
    if Path(path).suffix.lower() == ".mf4":
        import ddhcd_rt.wire.mf4  # noqa: F401  (python-can's MF4 reader with asammdf)
    frames = 0
    try:
        with can.LogReader(str(path)) as reader:
            for m in reader:
                dec.feed(m)
                frames += 1
    except OSError:
        raise  # a file that cannot be opened: the CLI's one line for OS errors
    except Exception as exc:  # noqa: BLE001 - each reader has its own errors (BLF, MDF,
        # struct, zlib, ...): a corrupt log is the user's file, not a bug here
        reader = Path(path).suffix or "no"
        raise UsageError(f"{path}: cannot read it as a CAN log ({reader} reader, after "
                         f"{frames} frames: {type(exc).__name__}: {exc})") from None
    if frames == 0:
        raise UsageError(f"{path}: no CAN frames in it")
    t0 = min((v[0][0] for v in series.values() if v), default=0)
    return {k: [((t - t0) / 1e9, m) for t, m in v] for k, v in series.items()}


def hold_spans(states: list[tuple[float, dict[str, Any]]]) -> list[tuple[float, float, str]]:
    """The controller's HOLDs from its CTRL_STATUS frames (time s, decoded): (from, to,
    reason), each from its first HOLD frame to the next frame in another state (the
    frame is sent at every change: a hold of a few samples has its own), or to the last
    frame if the recording ends in it. A shutdown's hold is not one."""
    spans: list[tuple[float, float, str]] = []
    start: tuple[float, str] | None = None
    for t, m in states:
        hold = int(m["State"]) == proto.STATE["HOLD"]
        if hold and start is None:
            # the live view's decoder names each value-table signal (``Reason_name``)
            start = (t, str(m.get("Reason_name", m["Reason"])))
        elif not hold and start is not None:
            spans.append((start[0], t, start[1]))
            start = None
    if start is not None and start[1] != "shutdown":
        spans.append((start[0], states[-1][0], start[1]))
    return spans


def plot_run(path: str | Path, out: str | Path) -> dict[str, int]:
    """The figure of the run in ``path`` to ``out`` (.png at 150 dpi, or .svg/.pdf); how
    many points each panel drew."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run = read_run(path)
    fig, ax = plt.subplots(5, 1, figsize=(9, 10), sharex=True, constrained_layout=True,
                           height_ratios=[3, 2, 2, 1, 1])
    pos, track = run.get("/ddhcd/POSITION", []), run.get("/ddhcd/tracking", [])
    ax[0].plot([t for t, _ in pos], [m["Position"] for _, m in pos], lw=1, label="position $x$")
    ax[0].plot([t for t, _ in track], [m["reference_mm"] for _, m in track], "--", lw=1,
               label="reference $x_{ref}$")
    ax[0].set_ylabel("$x$ / mm")
    ax[1].plot([t for t, _ in track], [m["error_mm"] for _, m in track], lw=1)
    ax[1].set_ylabel(r"$x - x_{ref}$ / mm")
    pr = run.get("/ddhcd/PRESSURE", [])
    ax[2].plot([t for t, _ in pr], [m["PressurePiston"] for _, m in pr], lw=1,
               label="piston side $p_p$")
    ax[2].plot([t for t, _ in pr], [m["PressureRod"] for _, m in pr], lw=1,
               label="rod side $p_r$")
    ax[2].set_ylabel("$p$ / bar")
    ap = run.get("/ddhcd/applied", [])
    ax[3].plot([t for t, _ in ap], [SOURCE_Y.get(m["source"], -1) for _, m in ap], ".",
               ms=2)
    ax[3].set_yticks(list(SOURCE_Y.values()), list(SOURCE_Y))
    ax[3].set_ylabel("rig applied")
    st = run.get("/ddhcd/CTRL_STATUS", [])
    ax[4].step([t for t, _ in st], [int(m["State"]) for _, m in st], where="post", lw=1)
    ax[4].set_yticks(sorted(proto.STATE.values()),
                     [n for n, _ in sorted(proto.STATE.items(), key=lambda kv: kv[1])])
    ax[4].set_ylabel("controller")
    ax[4].set_xlabel("$t$ / s")
    holds = hold_spans(st)
    for i, (t0, t1, why) in enumerate(holds):
        for a in ax:   # each HOLD over every panel, at least a sample wide
            a.axvspan(t0, max(t1, t0 + 0.002), color="C3", alpha=0.15, lw=0,
                      label="HOLD" if i == 0 and a is ax[0] else None)
        ax[4].annotate(why, (t0, proto.STATE["HOLD"]), fontsize=7, color="C3",
                       xytext=(2, 2), textcoords="offset points")
    for a in ax:
        a.grid(True, alpha=0.3)
        if a.get_legend_handles_labels()[0]:
            a.legend(loc="upper right", fontsize=8)
    fig.suptitle(f"{Path(path).name}: {len(pos)} samples, "
                 f"{len(holds)} HOLD{'s' if len(holds) != 1 else ''}")
    fig.savefig(out, dpi=150)
    plt.close(fig)
    return {"position": len(pos), "tracking": len(track), "pressure": len(pr),
            "applied": len(ap), "states": len(st), "holds": len(holds)}
