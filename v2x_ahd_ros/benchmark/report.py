"""docs/results.md + docs/results.json + the Fig. 6 PNG from the benchmark's results."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from .plan import CONDITIONS, METHODS


def _ap(e: dict[str, Any], thr: str, sort: str) -> str:
    return f"{e['ap'][sort][thr]:.3f}"


def _by_id(results: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {e["id"]: e for e in results["evals"]}


def table2(results: dict[str, Any]) -> list[str]:
    ev = _by_id(results)
    lat = results.get("latency", {})
    lines = ["| method | backbone | AP@0.5 per_frame | AP@0.7 per_frame | AP@0.5 global | "
             "AP@0.7 global | truck+bus recall@0.5 | test-time params | bytes/message | "
             "CPU ms/frame (cpu time) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for suffix, bb in (("", "Spare Pillar"), ("_pointpillar", "PointPillar")):
        for method, (_, _, label) in METHODS.items():
            e = ev.get(method + suffix)
            if e is None:
                continue
            lt = lat.get(method + suffix, {})
            b = e["bytes_per_message"]
            lines.append(
                f"| {label} | {bb} | {_ap(e, '0.5', 'per_frame')} | {_ap(e, '0.7', 'per_frame')}"
                f" | {_ap(e, '0.5', 'global_sort')} | {_ap(e, '0.7', 'global_sort')} | "
                f"{_large_recall(e)} | "
                f"{e['test_time_params']:,} | {'-' if b is None else f'{b:,.0f}'} | "
                f"{lt.get('wall_ms', float('nan')):.1f} ({lt.get('cpu_ms', float('nan')):.1f}) |")
    return lines


def _large_recall(e: dict[str, Any]) -> str:
    """Recall@0.5 of trucks and buses together (the v2 protocol's large vehicles)."""
    per = e.get("recall_per_class") or {}
    big = [v for c, v in per.items() if c in ("truck", "bus")]
    n = sum(v["gt"] for v in big)
    if not n:
        return "-"
    return f"{sum(v['recall_0.5'] * v['gt'] for v in big) / n:.3f} ({n} GT)"


def _latency_samples(results: dict[str, Any]) -> str:
    first = next(iter(results.get("latency", {}).values()), None)
    if not first or "mean_agents" not in first:
        return ""
    return f" ({first['samples']} samples, {first['mean_agents']:g} agents each on average)"


def table3(results: dict[str, Any]) -> list[str]:
    rows = sorted((e for e in results["evals"] if "table3" in e["tables"]),
                  key=lambda e: float(e["id"].split(":")[1]))
    lines = ["| T | AP@0.5 per_frame | AP@0.7 per_frame | AP@0.5 global | AP@0.7 global |",
             "|---|---|---|---|---|"]
    for e in rows:
        lines.append(f"| {e['id'].split(':')[1]} | {_ap(e, '0.5', 'per_frame')} | "
                     f"{_ap(e, '0.7', 'per_frame')} | {_ap(e, '0.5', 'global_sort')} | "
                     f"{_ap(e, '0.7', 'global_sort')} |")
    return lines


def table4(results: dict[str, Any]) -> list[str]:
    lines = ["| step | AP@0.5 per_frame | AP@0.7 per_frame | AP@0.5 global | AP@0.7 global | "
             "test-time params |", "|---|---|---|---|---|---|"]
    for e in (e for e in results["evals"] if "table4" in e["tables"]):
        lines.append(f"| {e['id'].split(':', 1)[1]} | {_ap(e, '0.5', 'per_frame')} | "
                     f"{_ap(e, '0.7', 'per_frame')} | {_ap(e, '0.5', 'global_sort')} | "
                     f"{_ap(e, '0.7', 'global_sort')} | {e['test_time_params']:,} |")
    return lines


def robustness(results: dict[str, Any]) -> list[str]:
    ev = _by_id(results)
    rob = [e for e in results["evals"] if "robustness" in e["tables"]]
    conds = [c[0] for c in CONDITIONS if any(e["condition"] == c[0] for e in rob)]
    lines = ["| method | " + " | ".join(conds) + " |", "|---|" + "---|" * len(conds)]
    for method, (_, _, label) in METHODS.items():
        cells = []
        for c in conds:
            e = ev.get(method if c == "clean" else f"{method}@{c}")
            cells.append("-" if e is None else _ap(e, "0.5", "per_frame"))
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return lines


def fig6(results: dict[str, Any], path: Path) -> Path:
    """Test-time parameters against AP@0.5 (per_frame) for the Table 2 rows."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    rows = [e for e in results["evals"] if "table2" in e["tables"]]
    aps = [e["ap"]["per_frame"]["0.5"] for e in rows] or [0.0]
    gap = 0.035 * max(max(aps) - min(aps), 0.05)   # label spacing, in AP units
    methods = list(dict.fromkeys(e["method"] for e in rows))
    colour = {m: plt.get_cmap("tab10")(i % 10) for i, m in enumerate(methods)}
    for backbone, marker in (("spare_pillar", "o"), ("point_pillar", "s")):
        group = sorted((e for e in rows if e["backbone"] == backbone),
                       key=lambda e: e["ap"]["per_frame"]["0.5"])
        label_y = -1.0
        for e in group:
            x, y = e["test_time_params"], e["ap"]["per_frame"]["0.5"]
            ax.scatter(x, y, marker=marker, color=colour[e["method"]])
            # The marker says the backbone; labels of close APs are pushed apart upwards.
            label_y = max(y, label_y + gap)
            ax.annotate(e["method"], (x, y), xytext=(x * 1.06, label_y), fontsize=7,
                        va="center")
    ax.set_xscale("log")
    ax.set_xlabel("test-time parameters")
    ax.set_ylabel("AP@0.5 (per_frame)")
    ax.set_title("Fig. 6: parameters vs AP (o Spare Pillar, s PointPillar)"
                 + (" [QUICK MODE]" if results.get("quick") else ""))
    ax.grid(alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _protocol(results: dict[str, Any]) -> list[str]:
    """How the runs trained: the warm-start sources, then every run of the tables from them."""
    pre = [t for t in results["trains"].values() if t["id"].startswith("pre_")]
    if not pre:
        return []
    iters = results.get("iterations_per_run", "?")
    return [f"Training: first the warm-start sources {', '.join(t['id'] for t in pre)} "
            f"({pre[0]['iterations']} iterations each, from scratch): the single-agent detector "
            "of each backbone and the early-fusion detector of each teacher architecture. Every "
            f"run of the tables then trains {iters} iterations (batch 2) starting from them: "
            "each weight of the same name and shape (student encoder, compressor, head; the "
            "teacher from the early-fusion source), the rest (fusion modules, the head behind "
            "a fusion that narrows the channels: V2VNet, V2X-ViT, MSA) from its initialization; "
            "what each run took is in its `OUT/runs/<id>/warm_start.json`. The none and early "
            "rows are their source trained on for the same iterations, so every row's encoder "
            "has trained as long."]


def write_report(results: dict[str, Any], md_path: Path, json_path: Path,
                 png_path: Path) -> None:
    quick = bool(results.get("quick"))
    fig6(results, png_path)
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(results, indent=1))
    head = ["# Benchmark results" + (" (QUICK MODE)" if quick else ""), ""]
    if quick:
        head += ["**Quick mode: tiny data (1 scenario per split, a few frames), a few training "
                 "iterations, a tiny grid and tiny channels. These numbers only prove that the "
                 "machinery runs end to end; they are NOT the paper comparison.**", ""]
    m = results["machine"]
    head += [f"Written by `{results['command']}` on {results['date']} "
             f"({m['platform']}, {m['cpu_count']} CPUs, torch {m['torch']}, "
             f"cuda {m['cuda']}, load average {m.get('loadavg_1min', '?')}); "
             f"total wall time {results.get('total_wall_s', results['wall_s']):.0f} s"
             f" over {len(results.get('legs', [])) or 1} call(s)"
             f" with {results.get('jobs', 1)} process(es) side by side.", "",
             f"Evaluation: the test split, every {results.get('frame_stride', 1)}-th frame of "
             f"every scenario with each vehicle as the ego "
             f"({results.get('eval_samples', '?')} samples"
             + (f", at most {results['max_frames']}" if results.get("max_frames") else "")
             + f"), protocol `{results.get('protocol', 'opencood')}` of `v2x-ahd-eval`"
             " (v2: cars, vans, trucks and buses are GT; pedestrians and cyclists don't care; "
             "the ego's own car is not GT).", "",
             f"Data: `{results['data']['command']}` "
             f"({'reused' if results['data']['reused'] else 'generated'}, "
             f"{results['data']['scenarios']}).", "",
             *(["Config overrides of every training run (`--set`): "
                + ", ".join(f"`{k}={v}`" for k, v in results["set"].items()) + ".", ""]
               if results.get("set") else []),
             *_protocol(results), ""]
    if not quick:
        head += ["What these tables show, and the experiments behind each explanation: "
                 "[results_discussion.md](results_discussion.md), written by hand about the "
                 "run of the date above (a rerun rewrites these tables, not that page).", ""]
    body = ["## Table 2: methods x backbones (test split)", "",
            "AP in both sort modes (per_frame = the OpenCOOD default; global = sorted by score). "
            "Test-time parameters count only what runs at inference (early fusion: the teacher "
            "encoder and head; none/late: encoder and head). Bytes per message: the feature "
            "codec's payload (where2comm: its sparse encoding), late: "
            "88 B per box each agent detects on its own sweep (what it shares), early: 16 B "
            "per point of an agent's cloud. CPU latency: one frame, every agent encoded "
            "+ fused, batch 1, one thread, median over the test samples with the methods taking "
            f"turns on each sample{_latency_samples(results)} (wall ms, process CPU ms in "
            "brackets).", "",
            *table2(results), "",
            "## Table 3: distillation temperature T (V2X-AHD, Spare Pillar)", "",
            *table3(results), "",
            "## Table 4: ablation", "",
            "baseline = PointPillar + max fusion, no distillation; +spare_pillar = Spare Pillar "
            "student; +ahd = + distillation from the early-fusion teacher; +msa = + MSA fusion "
            "(= V2X-AHD).", "", *table4(results), "",
            "## Robustness (AP@0.5 per_frame, Spare Pillar)", "",
            "noise_s: Gaussian x/y sigma s m and yaw sigma s deg on every non-ego pose at "
            "evaluation; latency: non-ego clouds and poses from 1-3 sweeps (100 ms each) "
            "earlier, their delay passed to the model (read by V2X-ViT).", "",
            *robustness(results), "",
            "## Fig. 6: parameters vs AP", "", f"![Fig. 6]({png_path.name})", "",
            "## Runs", "", "| run | iterations | wall s | s/iter (loop) | CPU s/iter | command |",
            "|---|---|---|---|---|---|"]
    for t in results["trains"].values():
        body.append(f"| {t['id']} | {t['iterations']} | {t['wall_s']} | "
                    f"{t.get('loop_s_per_iter', '-')} | {t['cpu_s_per_iter']} "
                    f"| `{t['command']}` |")
    body += ["", "Evaluation commands (reproduce a clean row with `v2x-ahd-eval`):", ""]
    for e in results["evals"]:
        if e["condition"] == "clean":
            body.append(f"- {e['id']}: `{e['eval_command']}`")
    if results.get("schedule"):
        body += ["", "## Budget (full CPU benchmark: 8 hours of this machine)", "",
                 "Training cost per configuration measured with `v2x-ahd-benchmark --measure N "
                 "--jobs J` (the benchmark's own configs and train split, batch 2, J one-thread "
                 "runs side by side as in the full run, wall seconds per iteration of the "
                 "training loop and start-up per run). The schedule gives every run the same "
                 "number of iterations:", "", results["schedule"]]
    md_path.write_text("\n".join(head + body) + "\n")
