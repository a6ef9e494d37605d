"""Markdown output the benchmarks share: ``--markdown PATH`` writes a benchmark's own result
table, so ``benchmarks/README.md`` includes tables the scripts produced, never numbers copied
by hand.

    from _markdown import add_option, Report
    ap = argparse.ArgumentParser(); add_option(ap)
    rep = Report("bench_render.py", "Bead renderer against a per-bead loop", note="...")
    rep.table(["method", "ms/frame"], [["render_frame", "12.3"]])
    rep.write(args.markdown)            # no-op when the option was not given

Run as a script, it copies every benchmarks/results/*.md into benchmarks/README.md
(between its markers).
"""

from __future__ import annotations

import os
import platform
import shlex
import sys
from pathlib import Path


def add_option(ap) -> None:
    """Add ``--markdown PATH`` to an :class:`argparse.ArgumentParser`."""
    ap.add_argument("--markdown", type=Path, default=None, metavar="PATH",
                    help="also write this run's result table(s) as markdown to PATH")


def table(headers, rows) -> str:
    """A markdown table: ``headers`` a list of column titles, ``rows`` lists of cells."""
    def cell(v):
        return str(v).replace("|", "\\|").replace("\n", " ")
    out = ["| " + " | ".join(cell(h) for h in headers) + " |",
           "| " + " | ".join("---" for _ in headers) + " |"]
    out += ["| " + " | ".join(cell(v) for v in r) + " |" for r in rows]
    return "\n".join(out) + "\n"


def machine() -> str:
    """One line naming the machine the numbers were measured on (no dates, no load)."""
    return f"{platform.system()} {platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}"


class Report:
    """Collects a benchmark's tables and writes them as one markdown section."""

    def __init__(self, script: str, title: str, note: str = ""):
        self.script, self.title, self.note = script, title, note
        self.parts: list[str] = []

    def table(self, headers, rows, caption: str = "") -> None:
        if caption:
            self.parts.append(caption + "\n")
        self.parts.append(table(headers, rows))

    def text(self, line: str) -> None:
        self.parts.append(line + "\n")

    def render(self) -> str:
        args, skip = [], False
        for a in sys.argv[1:]:                      # the command that made the table, without --markdown
            if skip:
                skip = False
            elif a == "--markdown":
                skip = True
            elif not a.startswith("--markdown="):
                args.append(shlex.quote(a))
        cmd = " ".join(["python", f"benchmarks/{self.script}"] + args)
        head = [f"### {self.title}", "", f"`{cmd}` ({machine()})", ""]
        if self.note:
            head += [self.note, ""]
        return "\n".join(head) + "\n" + "\n".join(self.parts)   # parts end in a newline: blank lines between

    def write(self, path) -> None:
        if path is None:
            return
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(self.render())
        print(f"markdown table written to {path}", file=sys.stderr)


BEGIN, END = "<!-- tables:begin (python benchmarks/_markdown.py) -->", "<!-- tables:end -->"


def assemble(readme: Path, results: Path) -> None:
    """Put every ``results/*.md`` (in name order) between the markers of ``readme``."""
    text = readme.read_text()
    if BEGIN not in text or END not in text:
        raise SystemExit(f"{readme}: markers {BEGIN!r} ... {END!r} missing")
    tables = "\n".join(p.read_text().rstrip() + "\n" for p in sorted(results.glob("*.md")))
    head, rest = text.split(BEGIN, 1)
    readme.write_text(head + BEGIN + "\n\n" + tables + "\n" + END + rest.split(END, 1)[1])


if __name__ == "__main__":
    here = Path(__file__).resolve().parent
    assemble(here / "README.md", here / "results")
    print(f"{here / 'README.md'}: tables of {len(list((here / 'results').glob('*.md')))} runs", file=sys.stderr)
