"""Rewrite the intervals the README quotes from the study's paired tests after make.sh has
regenerated paper_tables/compare_*.txt: each claim is found in the comparisons of the last
commit (git HEAD), and the same row and metric's new figures are written in its place.

    bash paper_tables/make.sh && python paper_tables/refresh_claims.py

The prose around the figures (what is separable, the seed counts) is the reader's to check:
this prints every claim whose p or holm crossed 0.05. tests/test_paper_tables.py checks the
result.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
NAMES = ("compare_longest6.txt", "compare_town05long.txt")
START, END = "**What seeds 0-", "- **How the routes end**"
NUM = r"[+-]\d+\.\d+"
# a claim as the README writes it; whitespace may wrap a line
CLAIM = re.compile(rf"({NUM})((?:\s+per\s+km)?\s+)\[({NUM}),\s+({NUM})\]"
                   r"(?:(,?\s+\(?p\s+)([=<])\s+(\d\.\d+)(?:(,\s+holm\s+)(<\s+)?(\d\.\d+))?)?")
RECORD = re.compile(rf"  ([^:]+): |(\w+) ({NUM}) \[({NUM}), ({NUM})\] p=(\d\.\d+) holm=(\d\.\d+)")


def records(text: str) -> dict:
    """{(row, metric): (diff, lo, hi, p, holm)} of one comparison file."""
    out, row = {}, None
    for m in RECORD.finditer(text):
        if m.group(1):
            row = m.group(1)
        else:
            out[(row, m.group(2))] = m.groups()[2:]
    return out


def by_figures(old: dict) -> dict:
    """(diff, lo, hi) -> key, for the figures that name a single row and metric."""
    seen: dict = {}
    for key, (d, lo, hi, *_) in old.items():
        seen.setdefault((d, lo, hi), []).append(key)
    return {k: v[0] for k, v in seen.items() if len(v) == 1}


def pretty(p: str) -> tuple[str, str]:
    """The README's spelling of a printed p: ("<", "0.001") below it, 3 decimals below 0.1."""
    v = float(p)
    if v < 0.001:
        return "<", "0.001"
    return "=", f"{v:.3f}" if v < 0.1 else f"{v:.2f}"


def rewrite(m: re.Match, old: dict, new: dict, rows: dict, crossed: list) -> str:
    """The claim with its figures replaced one by one, the words and line breaks between kept.
    `rows` maps figures to their (comparison file, row, metric) key."""
    key = rows.get((m.group(1), m.group(3), m.group(4)))
    if key is None or key not in new:
        print(f"left alone (not one row's figures): {' '.join(m.group(0).split())}", file=sys.stderr)
        return m.group(0)
    d, lo, hi, p, holm = new[key]
    before = old.get(key, new[key])
    for name, a, b in (("p", before[3], p), ("holm", before[4], holm)):
        if (float(a) < 0.05) != (float(b) < 0.05):
            crossed.append(f"{' '.join(key)}: {name} {a} -> {b}")
    (p_rel, p_val), (h_rel, h_val) = pretty(p), pretty(holm)
    spans = [(m.span(1), d), (m.span(3), lo), (m.span(4), hi)]
    if m.group(7):
        spans += [(m.span(6), p_rel), (m.span(7), p_val)]
    if m.group(10):                          # "holm < 0.001" or "holm 0.14": the "< " is group 9
        spans += [((m.end(8), m.start(10)), "< " if h_rel == "<" else ""), (m.span(10), h_val)]
    out, at = [], m.start()
    for (start, end), text in spans:
        out += [m.string[at:start], text]
        at = end
    return "".join(out) + m.string[at:m.end()]


def main() -> int:
    old, new = {}, {}
    for name in NAMES:
        path = f"paper_tables/{name}"
        head = subprocess.run(["git", "show", f"HEAD:{path}"], cwd=ROOT, capture_output=True, text=True)
        old |= {(name, *k): v for k, v in records(head.stdout).items()}
        new |= {(name, *k): v for k, v in records((ROOT / path).read_text()).items()}
    readme = (ROOT / "README.md").read_text()
    a, b = readme.index(START), readme.index(END)
    crossed: list = []
    # a claim that already quotes one row of the new comparisons keeps that row, so a second run
    # changes nothing (an old figure of one row can equal a new figure of another)
    rows = by_figures(old) | by_figures(new)
    block = CLAIM.sub(lambda m: rewrite(m, old, new, rows, crossed), readme[a:b])
    (ROOT / "README.md").write_text(readme[:a] + block + readme[b:])
    for line in crossed:
        print(f"crossed 0.05, check the prose: {line}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
