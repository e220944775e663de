"""Execute a diagnostics notebook with parameters and save the executed copy.

    python experiments/notebooks/run_notebook.py q_diagnostics --param run_dir=runs/x
    python experiments/notebooks/run_notebook.py compare_runs \
        --param 'run_dirs=["runs/n1", "runs/n4"]' --param 'labels=["n=1", "n=4"]' \
        --param out_dir=runs/compare_n
    python experiments/notebooks/run_notebook.py --build     # .ipynb from the percent-format .py
    python experiments/notebooks/run_notebook.py q_diagnostics --script --param run_dir=runs/x
                                                              # no Jupyter: run the .py twin

NAME is a notebook in this folder (``q_diagnostics``, ``compare_runs``) or a path to an .ipynb.
``--param KEY=VALUE``: VALUE is read as a Python literal (numbers, lists, None, True) and
otherwise taken as a string. The injected assignments are appended to the source of the cell
tagged ``parameters`` (so the defaults the caller does not set stay). The kernel starts in the
caller's working directory, so relative paths mean what they mean in the shell (a relative
run_dir that does not exist there is looked up from the repository root).

The executed copy goes to ``<out_dir>/<name>.executed.ipynb`` (out_dir as the notebook resolved
it), or to ``--output``. If a cell fails, the partial copy is written to
``$TMPDIR/<name>.failed.ipynb`` (or ``--output``) and the error is raised.

Each notebook has a jupytext-style percent-format twin ``<name>.py``; ``--build`` regenerates
the .ipynb files from the twins (the test checks that the two agree).
"""

from __future__ import annotations

import argparse
import ast
import copy
import json
import os
import re
import sys
import tempfile
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent
NOTEBOOKS = ("q_diagnostics", "compare_runs")
_PROBE = "__RUN_NOTEBOOK_OUT_DIR__="


# ---- percent format → notebook ------------------------------------------------------------
_CELL = re.compile(r"^# %%(?P<md> \[markdown\])?(?P<rest>.*)$")


def parse_cells(path: Path) -> list[dict]:
    """Cells of a jupytext-style percent-format script (``# %%`` code cells, ``# %% [markdown]``
    cells whose lines start with ``#``, optional ``tags=["..."]``): {md, lines, tags} each."""
    cells, cur = [], None
    for line in Path(path).read_text().splitlines():
        m = _CELL.match(line)
        if m:
            if cur is not None:
                cells.append(cur)
            tags = re.search(r"tags=(\[.*?\])", m.group("rest") or "")
            cur = {"md": bool(m.group("md")), "lines": [],
                   "tags": json.loads(tags.group(1)) if tags else []}
            continue
        if cur is None:  # text before the first cell marker (e.g. a header) is dropped
            continue
        cur["lines"].append(line)
    if cur is not None:
        cells.append(cur)
    return cells


def py_to_notebook(path: Path):
    """The percent-format script ``path`` as an nbformat v4 notebook."""
    import nbformat

    cells = parse_cells(path)
    nb = nbformat.v4.new_notebook()
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    nb.metadata["language_info"] = {"name": "python"}
    for c in cells:
        lines = c["lines"]
        while lines and not lines[-1].strip():
            lines.pop()
        while lines and not lines[0].strip():
            lines.pop(0)
        if c["md"]:
            src = "\n".join(re.sub(r"^# ?", "", l) if l.startswith("#") else l for l in lines)
            cell = nbformat.v4.new_markdown_cell(src)
        else:
            cell = nbformat.v4.new_code_cell("\n".join(lines))
        if c["tags"]:
            cell.metadata["tags"] = c["tags"]
        cell["id"] = f"cell-{len(nb.cells):02d}"  # stable ids: rebuilding gives the same file
        nb.cells.append(cell)
    return nb


def build(names=NOTEBOOKS) -> list[Path]:
    import nbformat

    out = []
    for name in names:
        nb = py_to_notebook(HERE / f"{name}.py")
        path = HERE / f"{name}.ipynb"
        nbformat.write(nb, path)
        out.append(path)
    return out


# ---- parameters -----------------------------------------------------------------------------
def parse_param(text: str) -> tuple[str, Any]:
    if "=" not in text:
        raise ValueError(f"--param {text!r}: expected KEY=VALUE")
    key, value = text.split("=", 1)
    key = key.strip()
    if not key.isidentifier():
        raise ValueError(f"--param {text!r}: {key!r} is not a Python identifier")
    try:
        return key, ast.literal_eval(value)
    except (ValueError, SyntaxError):
        return key, value


def _literal(v: Any) -> str:
    if isinstance(v, Path):
        v = str(v)
    if isinstance(v, (list, tuple)):
        v = [str(x) if isinstance(x, Path) else x for x in v]
    text = repr(v)
    ast.literal_eval(text)  # only plain literals can be injected
    return text


def inject_parameters(nb, params: dict[str, Any]):
    """Copy of ``nb`` whose ``parameters`` cell also assigns ``params`` (after the defaults)."""
    nb = copy.deepcopy(nb)
    cells = [c for c in nb.cells if "parameters" in c.get("metadata", {}).get("tags", [])]
    if not cells:
        raise ValueError("the notebook has no cell tagged 'parameters'")
    cell = cells[0]
    defaults = set(re.findall(r"^([A-Za-z_]\w*)\s*=", cell.source, re.M))
    unknown = sorted(set(params) - defaults)
    if unknown:
        raise ValueError(f"unknown parameter(s) {unknown}; this notebook takes {sorted(defaults)}")
    if params:
        lines = [f"{k} = {_literal(v)}" for k, v in params.items()]
        cell.source = cell.source.rstrip() + "\n\n# Parameters injected by run_notebook.py\n" + "\n".join(lines)
    return nb


# ---- execution ------------------------------------------------------------------------------
def execute_script(name: str, params: dict[str, Any] | None = None) -> Path | None:
    """Run the percent-format twin ``<name>.py`` in this process, no Jupyter needed (for a
    machine without nbclient, e.g. the GPU image): the code cells in order, ``params`` assigned
    after the ``parameters`` cell's defaults exactly as for the notebook. Figures are written
    as files (matplotlib's Agg backend); returns the notebook's ``out_dir``."""
    path = HERE / f"{Path(name).stem}.py"
    if not path.exists():
        raise FileNotFoundError(f"notebook script {path} not found (known: {list(NOTEBOOKS)})")
    params = dict(params or {})
    cells = [c for c in parse_cells(path) if not c["md"]]
    tagged = [c for c in cells if "parameters" in c["tags"]]
    if not tagged:
        raise ValueError(f"{path.name} has no cell tagged 'parameters'")
    defaults = set(re.findall(r"^([A-Za-z_]\w*)\s*=", "\n".join(tagged[0]["lines"]), re.M))
    unknown = sorted(set(params) - defaults)
    if unknown:
        raise ValueError(f"unknown parameter(s) {unknown}; this notebook takes {sorted(defaults)}")
    tagged[0]["lines"] = tagged[0]["lines"] + [f"{k} = {_literal(v)}" for k, v in params.items()]
    source = "\n".join("\n".join(c["lines"]) for c in cells)
    os.environ.setdefault("AC3_JAX_ROOT", str(ROOT))
    os.environ["MPLBACKEND"] = "Agg"
    scope: dict[str, Any] = {"__name__": "__main__", "__file__": str(path)}
    exec(compile(source, str(path), "exec"), scope)
    out_dir = scope.get("out_dir")
    return Path(out_dir).resolve() if out_dir is not None else None


def resolve_notebook(name: str | os.PathLike) -> Path:
    p = Path(name)
    if p.suffix == ".ipynb" and p.exists():
        return p.resolve()
    q = HERE / f"{p.stem if p.suffix else p.name}.ipynb"
    if q.exists():
        return q
    raise FileNotFoundError(f"notebook {name!r} not found (known: {list(NOTEBOOKS)})")


def execute_notebook(name: str | os.PathLike, params: dict[str, Any] | None = None,
                     cwd: str | os.PathLike | None = None, output: str | os.PathLike | None = None,
                     timeout: int = 1800, kernel_name: str = "python3") -> tuple[Path, Path | None]:
    """Run the notebook top to bottom; returns (path of the executed copy, out_dir)."""
    import nbformat
    from nbclient import NotebookClient
    from nbclient.exceptions import CellExecutionError

    path = resolve_notebook(name)
    nb = inject_parameters(nbformat.read(path, as_version=4), dict(params or {}))
    probe = nbformat.v4.new_code_cell(
        f"from pathlib import Path as _P\nprint({_PROBE!r} + str(_P(out_dir).resolve()))")
    probe["id"] = "run-notebook-probe"
    nb.cells.append(probe)
    os.environ.setdefault("AC3_JAX_ROOT", str(ROOT))  # inherited by the kernel
    client = NotebookClient(nb, timeout=timeout, kernel_name=kernel_name,
                            resources={"metadata": {"path": str(Path(cwd or os.getcwd()).resolve())}})
    try:
        client.execute()
    except CellExecutionError:
        nb.cells.pop()
        failed = Path(output) if output else Path(tempfile.gettempdir()) / f"{path.stem}.failed.ipynb"
        nbformat.write(nb, failed)
        print(f"execution failed; partial notebook: {failed}", file=sys.stderr)
        raise
    out_dir = None
    for o in nb.cells[-1].get("outputs", []):
        for line in o.get("text", "").splitlines():
            if line.startswith(_PROBE):
                out_dir = Path(line[len(_PROBE):])
    nb.cells.pop()
    if output:
        dest = Path(output)
    elif out_dir is not None:
        dest = out_dir / f"{path.stem}.executed.ipynb"
    else:
        dest = Path(tempfile.gettempdir()) / f"{path.stem}.executed.ipynb"
    dest.parent.mkdir(parents=True, exist_ok=True)
    nbformat.write(nb, dest)
    return dest, out_dir


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("notebook", nargs="?", help=f"one of {list(NOTEBOOKS)} or a path to an .ipynb")
    ap.add_argument("--param", "-p", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--output", "-o", help="where to write the executed notebook")
    ap.add_argument("--timeout", type=int, default=1800, help="seconds per cell")
    ap.add_argument("--kernel", default="python3")
    ap.add_argument("--build", action="store_true", help="regenerate the .ipynb files from the .py twins")
    ap.add_argument("--script", action="store_true",
                    help="run the .py twin in this process instead of the notebook (no Jupyter needed)")
    args = ap.parse_args(argv)
    if args.build:
        for p in build():
            print(f"wrote {p}")
        if not args.notebook:
            return 0
    if not args.notebook:
        ap.error("a notebook name is needed (or --build)")
    params = dict(parse_param(p) for p in args.param)
    if args.script:
        out_dir = execute_script(args.notebook, params)
        print(f"ran {args.notebook} as a script; outputs in: {out_dir}")
        return 0
    dest, out_dir = execute_notebook(args.notebook, params, output=args.output,
                                     timeout=args.timeout, kernel_name=args.kernel)
    print(f"executed notebook: {dest}")
    if out_dir is not None:
        print(f"outputs in: {out_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
