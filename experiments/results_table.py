"""Markdown results table from grid summaries (``experiments/results/<name>/summary.json``).

  python experiments/results_table.py experiments/results/main/summary.json [more ...]
  python experiments/results_table.py --readme experiments/results/main experiments/results/nC

Prints one table per grid (task, method, success mean ± std over seeds, env steps, wall-clock,
card), each followed by the command that regenerates that grid (and, for runs made over several
trainer calls, each call's ``max_wall_s`` from the run markers: the command, then ``--extend``
per further call). ``--readme`` also replaces the
block between ``<!-- results:begin -->`` and ``<!-- results:end -->`` in README.md (``--readme-path
PATH`` for another file; the markers are added in a "## Results" section at the end if missing),
with the command that regenerates the block itself under it. Arguments may be summary files or
grid folders. ``--partial`` summarises each grid afresh from its run folders and includes runs
that were cut off before writing their summary (a device call's deadline), marked ``, cut``
with a note under the table; their numbers are those of their evaluations so far.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BEGIN, END = "<!-- results:begin -->", "<!-- results:end -->"


def _num(x: float) -> str:
    if x is None:
        return "–"
    x = float(x)
    if abs(x) >= 1e6:
        return f"{x / 1e6:.3g}M"
    if abs(x) >= 1e4:
        return f"{x / 1e3:.3g}k"
    return f"{x:.0f}"


def _duration(mean: float | None, std: float | None) -> str:
    if mean is None:
        return "–"
    scale, unit = (3600.0, "h") if mean >= 2 * 3600 else (60.0, "min") if mean >= 120 else (1.0, "s")
    fmt = "{:.1f}" if scale > 1 else "{:.0f}"
    out = fmt.format(mean / scale)
    if std:
        out += " ± " + fmt.format(std / scale)
    return f"{out} {unit}"


def _display(path: Path) -> str:
    path = Path(path).resolve()
    try:
        return str(path.relative_to(ROOT))
    except ValueError:
        return str(path)


def load(path: str | Path, partial: bool = False) -> tuple[Path, dict]:
    p = Path(path)
    if p.is_dir():
        p = p / "summary.json"
    if partial:
        if not p.parent.is_dir():
            raise FileNotFoundError(f"{p.parent} is not a grid folder")
        if str(ROOT) not in sys.path:
            sys.path.insert(0, str(ROOT))
        from experiments.run import summarize

        return p, summarize(p.parent, write=False, partial=True)
    if not p.exists():
        raise FileNotFoundError(f"{p} not found (run experiments/run.py for that grid first)")
    return p, json.loads(p.read_text())


def rows(summary: dict) -> list[list[str]]:
    out = []
    for e in summary["entries"]:
        n = len(e["seeds"])
        if e["success_mean"] is None:
            succ = "–"
        else:
            succ = f"{e['success_mean']:.3f} ± {e['success_std']:.3f} ({n} seed{'s' if n != 1 else ''})"
        steps = _num(e["env_steps_mean"])
        if e.get("trainer_method") == "bc" or not e["env_steps_mean"]:
            steps = f"{steps} ({_num(e['updates_mean'])} updates)"
        method = e["method"] + (", cut" if e.get("unfinished_runs") else "")
        out.append([e["task"], method, succ, steps,
                    _duration(e["wall_s_mean"], e["wall_s_std"]), e.get("device") or "–"])
    return out


HEADER = ["task", "method", "success (mean ± std over seeds)", "env steps", "wall-clock", "card"]


def table(summary: dict, source: Path) -> str:
    lines = [f"**{summary.get('name', source.parent.name)}** (`{_display(source)}`)", "",
             "| " + " | ".join(HEADER) + " |", "|" + "---|" * len(HEADER)]
    lines += ["| " + " | ".join(r) + " |" for r in rows(summary)]
    eps = sorted({e.get("eval_episodes") for e in summary["entries"] if e.get("eval_episodes")})
    lines += ["", f"Success: per seed the mean eval success rate of the last 3 evaluations "
              f"({'/'.join(map(str, eps)) or '?'} episodes each); ± is the population std over "
              "seeds. Wall-clock includes start-up and compilation."]
    asc = [e for e in summary["entries"] if e.get("ascent_success_mean") is not None]
    if asc:  # eval_ascent_steps > 0: a diagnostic beside the paper's actor-only score above
        lines += ["", "The same checkpoints evaluated with test-time Q ascent (`eval_ascent_steps`, "
                  "beyond the paper; not the table's score): " + "; ".join(
                      f"{e['task']} {e['method']} {e['ascent_success_mean']:.3f} ± "
                      f"{e['ascent_success_std']:.3f}" for e in asc) + "."]
    if any(e.get("unfinished_runs") for e in summary["entries"]):
        lines += ["", "cut: the run was killed by the device call's deadline before it wrote its "
                  "summary; success, steps and wall-clock are those of its evaluations so far."]
    cmds = summary.get("commands") or ([summary["command"]] if summary.get("command") else [])
    if cmds:
        lines += ["", "Regenerate (finished runs are skipped; `--force` retrains):", ""]
        lines += [f"    {c}" for c in cmds]
        walls = attempt_walls(source.parent)
        if len(walls) > 1:
            lines += ["", f"These runs took {len(walls)} attempts (trainer calls, e.g. one per "
                      "device call), each ended by its `max_wall_s` or the call's deadline and the "
                      "next resumed from the checkpoint: "
                      f"the command with `--set max_wall_s={walls[0]}`, then "
                      + ", then ".join(f"`--extend` with `max_wall_s={w}`" for w in walls[1:])
                      + ". Without a limit per call, drop `max_wall_s` and set "
                      "`total_env_steps` to the table's env steps."]
    return "\n".join(lines)


def attempt_walls(grid_dir: Path) -> list[str]:
    """The ``max_wall_s`` of each attempt (trainer call) of the grid's run with the most
    attempts, from the run markers experiments/run.py writes (``read_marker``); "none" for an
    attempt without one; [] when the folder holds no markers."""
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    from experiments.run import MARKER, read_marker

    best: list[str] = []
    for marker in sorted(Path(grid_dir).glob(f"*/{MARKER}")):
        walls = []
        for a in read_marker(marker.parent).get("attempts", []):
            argv = [str(x) for x in a.get("argv", [])]
            walls.append(next((argv[i + 1] for i, x in enumerate(argv[:-1]) if x == "--max_wall_s"),
                              "none"))
        if len(walls) > len(best):
            best = walls
    return best


def render(paths: list[str | Path], partial: bool = False) -> str:
    parts = []
    for p in paths:
        src, s = load(p, partial)
        parts.append(table(s, src))
    return "\n\n".join(parts)


def replace_block(text: str, block: str) -> str:
    body = f"{BEGIN}\n{block}\n{END}"
    if BEGIN in text and END in text and text.index(BEGIN) < text.index(END):
        i, j = text.index(BEGIN), text.index(END) + len(END)
        return text[:i] + body + text[j:]
    if BEGIN in text or END in text:
        raise ValueError(f"README has only one of {BEGIN} / {END} (or in the wrong order); fix it by hand")
    return text.rstrip("\n") + "\n\n## Results\n\n" + body + "\n"


def main(argv: list[str] | None = None) -> str:
    p = argparse.ArgumentParser(prog="python experiments/results_table.py",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("summaries", nargs="+", help="grid summary.json files or grid folders")
    p.add_argument("--readme", action="store_true",
                   help="replace the results block of README.md (or of --readme-path)")
    p.add_argument("--readme-path", default=str(ROOT / "README.md"), help="default %(default)s")
    p.add_argument("--partial", action="store_true",
                   help="summarise the grids afresh, runs cut off before their summary included")
    args = p.parse_args(argv)
    out = render(args.summaries, args.partial)
    print(out)
    if args.readme:
        regen = shlex.join(["python", "experiments/results_table.py", "--readme",
                            *(["--partial"] if args.partial else []),
                            *[_display(load(s, args.partial)[0]) for s in args.summaries]])
        block = out + f"\n\nThis block: `{regen}`"
        path = Path(args.readme_path)
        text = path.read_text() if path.exists() else ""
        path.write_text(replace_block(text, block))
        print(f"\nupdated {path}")
    return out


if __name__ == "__main__":
    try:
        main()
    except (FileNotFoundError, ValueError) as e:
        sys.exit(f"error: {e}")
