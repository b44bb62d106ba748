"""Execute the notebooks from a clean state and check their conclusions.

    .venv/bin/python notebooks/execute.py                 # check (what CI runs)
    .venv/bin/python notebooks/execute.py --write         # re-execute, save outputs in place
    .venv/bin/python notebooks/execute.py 02_gradients    # only some notebooks

Every notebook's last code cell prints one line ``FINDINGS {...}``: a JSON object of the numbers
its conclusions rest on. Check mode executes a fresh copy of each notebook (outputs stripped, a
new kernel on this interpreter, working directory ``notebooks/``) and exits with status 1 if a
cell raises, if a notebook prints no findings, or if the fresh findings differ from those in the
committed outputs: numbers within a relative tolerance (``--rtol``, default 1e-6) or an absolute
one (``--atol``, default 1e-13: a zero computed as ``1.8e-15`` on one CPU and ``-0.0`` on
another), everything else exactly. ``--write`` executes the same way and saves the notebooks
with their new outputs.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
MARKER = "FINDINGS "
KERNEL_NAME = "dobjax-notebooks"


def notebooks(names: list[str] | None = None) -> list[Path]:
    """The notebooks to run: all of ``notebooks/*.ipynb``, or those named (file name, stem or
    the start of the stem, e.g. ``02``)."""
    found = sorted(HERE.glob("*.ipynb"))
    if not names:
        return found
    chosen = []
    for name in names:
        match = [p for p in found if p.name == name or p.stem.startswith(name)]
        if not match:
            raise SystemExit(f"no notebook named {name!r} in {HERE.name}/")
        chosen += match
    return chosen


def findings_of(nb) -> dict[str, Any] | None:
    """The JSON object after the last ``FINDINGS`` marker in the notebook's stdout outputs."""
    found = None
    for cell in nb.cells:
        if cell.cell_type != "code":
            continue
        for out in cell.get("outputs", []):
            if out.get("output_type") != "stream" or out.get("name") != "stdout":
                continue
            text = out.get("text", "")
            text = "".join(text) if isinstance(text, list) else text
            for line in text.splitlines():
                if line.startswith(MARKER):
                    found = json.loads(line[len(MARKER) :])
    return found


def compare(committed: Any, fresh: Any, *, rtol: float = 1e-6, atol: float = 0.0, path="") -> list:
    """Differences between two findings objects, as ``"path: committed != fresh"`` lines.

    Numbers (not booleans) agree when ``|a - b| <= max(rtol * max(|a|, |b|), atol)`` or both are
    NaN; dictionaries need the same keys, lists the same length; anything else must be equal.
    """
    where = path or "findings"
    if _is_number(committed) and _is_number(fresh):
        a, b = float(committed), float(fresh)
        if (math.isnan(a) and math.isnan(b)) or math.isclose(a, b, rel_tol=rtol, abs_tol=atol):
            return []
        return [f"{where}: {committed!r} != {fresh!r}"]
    if isinstance(committed, dict) and isinstance(fresh, dict):
        diffs = []
        for key in sorted(set(committed) | set(fresh)):
            sub = f"{path}.{key}" if path else str(key)
            if key not in fresh:
                diffs.append(f"{sub}: missing from the fresh run")
            elif key not in committed:
                diffs.append(f"{sub}: not in the committed outputs")
            else:
                diffs += compare(committed[key], fresh[key], rtol=rtol, atol=atol, path=sub)
        return diffs
    if isinstance(committed, list) and isinstance(fresh, list):
        if len(committed) != len(fresh):
            return [f"{where}: length {len(committed)} != {len(fresh)}"]
        diffs = []
        for i, (a, b) in enumerate(zip(committed, fresh, strict=True)):
            diffs += compare(a, b, rtol=rtol, atol=atol, path=f"{where}[{i}]")
        return diffs
    if type(committed) is not type(fresh) or committed != fresh:
        return [f"{where}: {committed!r} != {fresh!r}"]
    return []


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _kernel_manager(kernel_dir: Path):
    """A kernel manager for this interpreter (the virtual environment's), whatever is installed."""
    from ipykernel.kernelspec import write_kernel_spec
    from jupyter_client.kernelspec import KernelSpecManager
    from jupyter_client.manager import KernelManager

    if not (kernel_dir / KERNEL_NAME).exists():
        write_kernel_spec(kernel_dir / KERNEL_NAME)
    ksm = KernelSpecManager(kernel_dirs=[str(kernel_dir)], ensure_native_kernel=False)
    return KernelManager(kernel_name=KERNEL_NAME, kernel_spec_manager=ksm)


def execute(path: Path, kernel_dir: Path, timeout: int):
    """Executes a clean copy of the notebook; returns it with its outputs."""
    import nbformat
    from nbclient import NotebookClient

    nb = nbformat.read(path, as_version=4)
    for cell in nb.cells:
        if cell.cell_type == "code":
            cell.outputs = []
            cell.execution_count = None
    client = NotebookClient(
        nb,
        km=_kernel_manager(kernel_dir),
        timeout=timeout,
        record_timing=False,
        resources={"metadata": {"path": str(path.parent)}},
    )
    client.execute()
    return nb


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("names", nargs="*", help="notebooks to run (default: all)")
    parser.add_argument("--write", action="store_true", help="save the outputs in place")
    parser.add_argument("--rtol", type=float, default=1e-6, help="relative tolerance (1e-6)")
    parser.add_argument(
        "--atol", type=float, default=1e-13,
        help="absolute tolerance (1e-13): the rounding noise of an exact zero, such as Q's "
        "off-diagonal entries, which differs between CPUs",
    )  # fmt: skip
    parser.add_argument("--timeout", type=int, default=600, help="seconds per cell (600)")
    args = parser.parse_args(argv)

    import nbformat
    from nbclient.exceptions import CellExecutionError

    failed = []
    with tempfile.TemporaryDirectory() as tmp:
        for path in notebooks(args.names):
            committed = findings_of(nbformat.read(path, as_version=4))
            t0 = time.perf_counter()
            try:
                nb = execute(path, Path(tmp), args.timeout)
            except CellExecutionError as e:
                print(f"FAIL {path.name}: a cell raised\n{e}", file=sys.stderr)
                failed.append(path.name)
                continue
            wall = time.perf_counter() - t0
            fresh = findings_of(nb)
            problems = []
            if fresh is None:
                problems.append(f"no '{MARKER.strip()}' line in the outputs")
            elif args.write:
                nbformat.write(nb, path)
                if committed is not None:
                    for change in compare(committed, fresh, rtol=args.rtol, atol=args.atol):
                        print(f"     {path.name} changed: {change}")
            elif committed is None:
                problems.append("the committed notebook has no findings: run with --write")
            else:
                problems = compare(committed, fresh, rtol=args.rtol, atol=args.atol)
            if problems:
                failed.append(path.name)
                print(f"FAIL {path.name} ({wall:.1f} s):", file=sys.stderr)
                for p in problems:
                    print(f"  {p}", file=sys.stderr)
            else:
                done = "executed and saved" if args.write else "findings match"
                print(f"ok   {path.name}: {done} ({wall:.1f} s)")
    if failed:
        print(f"{len(failed)} notebook(s) failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
