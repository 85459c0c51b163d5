"""``v2x-ahd-params``: parameter counts per module, train-time against test-time (the paper's
Fig. 6: the teacher and its head exist only while training)."""

from __future__ import annotations

import argparse
import json
import sys

from torch import nn

from ..config import ConfigError, load_config
from .detector import V2XAHD


def count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def parameter_report(model: V2XAHD) -> dict[str, object]:
    rows: list[dict[str, object]] = []
    test = model.test_time_modules()
    for name, mod in model.train_time_modules().items():
        children = {c: count(m) for c, m in mod.named_children()}
        rows.append({"module": name, "params": count(mod), "test_time": name in test,
                     "children": children})
    train_total = sum(int(r["params"]) for r in rows)
    test_total = sum(int(r["params"]) for r in rows if r["test_time"])
    return {"rows": rows, "train_time": train_total, "test_time": test_total}


def format_report(rep: dict[str, object], name: str) -> str:
    lines = [f"config {name}", f"{'module':<28}{'params':>14}  used at", "-" * 52]
    for r in rep["rows"]:  # type: ignore[union-attr]
        used = "train+test" if r["test_time"] else "train"
        lines.append(f"{r['module']:<28}{r['params']:>14,}  {used}")
        for c, n in r["children"].items():
            lines.append(f"  {c:<26}{n:>14,}")
    lines += ["-" * 52, f"{'train-time total':<28}{rep['train_time']:>14,}",
              f"{'test-time total':<28}{rep['test_time']:>14,}"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="v2x-ahd-params", description=__doc__)
    ap.add_argument("--config", required=True, nargs="+", help="one or more model YAML files")
    ap.add_argument("--json", action="store_true", help="print JSON instead of a table")
    args = ap.parse_args(argv)
    out = {}
    for path in args.config:
        try:
            cfg = load_config(path)
        except ConfigError as exc:
            print(f"v2x-ahd-params: {exc}", file=sys.stderr)
            return 2
        rep = parameter_report(V2XAHD(cfg))
        out[cfg.name] = rep
        if not args.json:
            print(format_report(rep, f"{cfg.name} ({path})"))
            print()
    if args.json:
        print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
