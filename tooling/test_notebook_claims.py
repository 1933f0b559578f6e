"""Every factual sentence of the walk-through (experiments.ipynb) is backed where its result is made.

A sentence that holds a digit, or a word that claims (always, never, every, only, best, more, less, than, a colour),
ends with an invisible marker saying what backs it:

    <!-- check: LABEL -->   LABEL is printed by a code cell (its saved output, which test_maxher.py proves current)
                            or is part of an assert line of a code cell
    <!-- code: EXPR -->     EXPR, about the project's code or saved results, is true (evaluated here)
    <!-- paper: WHERE -->   the sentence says what the paper says, at WHERE (a section, figure, equation or Alg. 1)
    <!-- timing -->         a timing, quoted with its machine and load

References (§3, Eq. (8), Fig. 5, Sec. IV-B, erratum 4, exercise 6, 1D, 2D), code spans and formulas are not
claims, nor are the "Look for" and "Try it" lines and questions.

Run:  python -m pytest -q tooling/test_notebook_claims.py
"""

import ast
import inspect
import json
import os
import re
import sys
from pathlib import Path

import numpy as np
import pytest

import envs
import maxher
import nets
import tooling.config

ROOT = Path(__file__).resolve().parent.parent
TRIGGER = re.compile(r"\d|\b(always|never|every|only|best|more|less|than|red|blue|orange|green|yellow|purple|black|"
                     r"grey|gray|white)\b", re.I)
REFERENCE = re.compile(
    r"\b(Figs?|Eqs?|Sec|Alg)\u00b7\s?[IVX\d()–-]+[a-z]?|§\s?[A-Z]?\.?\d+(\.\d+)?(\s?[–-]\s?\d+(\.\d+)?)?"
    r"|\bA\.\d+|\berrat(um|a)\s\d+(\s?(and|,|–)\s?\d+)*|\b[Ee]xercises?\s\d+(\s?(and|,|–)\s?\d+)*|\b[12]D\b"
    r"|\(\d+\)|\bQ\*|\bAlgorithm\s1\b")
MARKER = re.compile(r"<!--\s*(\w+)\b:?\s*(.*?)\s*-->", re.S)
KINDS = ("check", "code", "paper", "timing")


def sentences(markdown):
    """(sentence, [(kind, text) of the markers right after it]) for every sentence of a markdown cell's prose."""
    found = []

    def keep(m):
        found.append((m.group(1), m.group(2)))
        return f" \u27e6{len(found) - 1}\u27e7"

    text = MARKER.sub(keep, markdown)
    text = re.sub(r"\$\$.*?\$\$", " ", text, flags=re.S)
    text = re.sub(r"`[^`]*`", "CODE", text)
    text = re.sub(r"\$[^$]*\$", "MATH", text)
    text = re.sub(r"\]\([^)]*\)", "]", text)
    text = re.sub(r"<[^>]+>", " ", text)
    text = "\n".join(line for line in text.splitlines() if not line.lstrip().startswith(("#", "|")))
    text = re.sub(r"\b(Figs?|Eqs?|Sec|Alg|e\.g|i\.e|cf|vs|etc)\.\s+", "\\1\u00b7 ", text)  # no sentence ends there
    for part in re.split(r"(?<=[.!?])\s+(?!\s*\u27e6)|\n\s*\n|\n\s*(?:[*-]|\d+\.)\s+", text):
        part = " ".join(part.split())
        if not part or re.fullmatch(r"\d+\.", part):
            continue
        markers = [found[int(i)] for i in re.findall("\u27e6(\\d+)\u27e7", part)]
        yield re.sub("\u27e6\\d+\u27e7", "", part).strip(), markers


def is_claim(sentence):
    if sentence.startswith(("**Look for:**", "*Try it:")) or sentence.endswith("?"):
        return False
    return bool(TRIGGER.search(REFERENCE.sub("", sentence)))


def normal(text):
    return " ".join(text.split())


def evidence(nb):
    """What a check marker may name: the saved outputs of the code cells, and their assert lines."""
    printed, asserted = [], []
    for cell in nb["cells"]:
        if cell["cell_type"] != "code":
            continue
        for out in cell.get("outputs", []):
            for text in (out.get("text", ""), out.get("data", {}).get("text/plain", "")):
                printed.append("".join(text) if isinstance(text, list) else text)
        source = "".join(cell["source"])
        lines = source.splitlines()
        tree = ast.parse("\n".join("" if line.lstrip().startswith(("%", "!")) else line for line in lines))
        asserted += ["\n".join(lines[node.lineno - 1:node.end_lineno]) for node in ast.walk(tree)
                     if isinstance(node, ast.Assert)]  # whole lines, so a comment beside an assert counts too
    return normal("\n".join(printed)), [normal(line) for line in asserted]


def imports(nb):
    """The top-level modules the notebook's code cells import."""
    names = set()
    for cell in nb["cells"]:
        if cell["cell_type"] == "code":
            source = "".join(cell["source"])
            names |= {m.split(".")[0] for m in re.findall(r"^\s*(?:from|import)\s+([\w.]+)", source, flags=re.M)}
    return names


def try_its(nb):
    """The sections (their numbers, in order) whose markdown has a "Try it" line."""
    section, out = None, []
    for cell in nb["cells"]:
        source = "".join(cell["source"])
        if cell["cell_type"] == "markdown":
            heading = re.search(r"^## (\d+)\.", source, flags=re.M)
            section = heading.group(1) if heading else section
            if "*Try it:" in source:
                out.append(section)
    return out


def problems(nb, namespace):
    """Every unbacked claim of ``nb``: an unmarked claim, or a marker whose backing is not there."""
    printed, asserted = evidence(nb)
    out = []
    for i, cell in enumerate(nb["cells"]):
        if cell["cell_type"] != "markdown":
            continue
        for sentence, markers in sentences("".join(cell["source"])):
            where = f"cell {i}: {sentence[:90]!r}"
            if is_claim(sentence) and not markers:
                out.append(f"{where}: a claim without a marker")
            for kind, text in markers:
                if kind not in KINDS:
                    out.append(f"{where}: unknown marker {kind!r}")
                elif kind == "check" and not (text and (normal(text) in printed
                                                        or any(normal(text) in a for a in asserted))):
                    out.append(f"{where}: nothing prints or asserts {text!r}")
                elif kind == "code" and eval(text, dict(namespace)) is not True:  # noqa: S307  (the notebook's text)
                    out.append(f"{where}: {text!r} is not true")
                elif kind == "paper" and not re.match(r"(Sec\.|Alg\.|Fig\.|Eq\.|Table)", text):
                    out.append(f"{where}: 'paper' must say where: {text!r}")
                elif kind == "timing" and not re.search(r"\d+(\.\d+)?\s?(s|seconds?|minutes?)\b", sentence):
                    out.append(f"{where}: a timing marker on a sentence with no time")
    return out


@pytest.fixture()
def namespace(monkeypatch):
    monkeypatch.chdir(ROOT)
    with open("studies/results/groundtruth.json") as f:
        gt = json.load(f)
    with open("studies/results/sweep.json") as f:
        sweep = json.load(f)
    with open("experiments.ipynb", encoding="utf-8") as f:
        nb = json.load(f)
    return {"maxher": maxher, "nets": nets, "envs": envs, "tooling": tooling, "np": np, "json": json, "os": os,
            "sys": sys, "inspect": inspect, "Config": maxher.Config, "Agent": maxher.Agent,
            "PointGoalEnv": envs.PointGoalEnv,
            "README": (ROOT / "README.md").read_text(encoding="utf-8"),
            "STUDIES": (ROOT / "studies" / "README.md").read_text(encoding="utf-8"), "SWEEP": sweep["table"],
            "SWEEP_SEEDS": sweep["seeds"], "TEST_MAXHER": (ROOT / "test_maxher.py").read_text(encoding="utf-8"),
            "GT": gt["table"], "GT_SEEDS": gt["seeds"], "NB": nb, "imports": imports, "try_its": try_its}


def test_every_claim_of_the_walk_through_is_backed_where_its_result_is_made(namespace):
    """Catches a sentence that quotes a result nothing prints or asserts ("final is always 1" beside 0.84), a
    colour or count read wrongly, a marker naming a label no cell makes, and a claim about the code that is false."""
    found = problems(namespace["NB"], namespace)
    assert not found, "\n".join(found)


def test_the_claim_check_fails_on_what_it_must_catch(namespace):
    """Catches a claim check that cannot fail: an unmarked claim, a check of nothing, a false code claim, a paper
    marker without a place, a timing without a time."""
    def cells(*texts):
        return {"cells": [{"cell_type": "code", "source": ["print('final mean goal time 0.84')\n",
                                                           "assert t < 1, 'final can end earlier'\n"],
                           "outputs": [{"output_type": "stream", "text": "final mean goal time 0.84\n"}]}]
                + [{"cell_type": "markdown", "source": [t]} for t in texts]}

    good = cells("`final` ends at 0.84 on average. <!-- check: final mean goal time 0.84 -->",
                 "It can end earlier. <!-- check: final can end earlier -->",
                 "The tolerance is 0.05. <!-- code: PointGoalEnv(dim=1).tolerance == 0.05 -->",
                 "The paper says ε decays every episode. <!-- paper: Sec. IV-B -->",
                 "It took 112 s on 2 cores. <!-- timing -->", "**Look for:** the 2 panels.", "Why 5 seeds?")
    assert problems(good, namespace) == []
    for bad in ("`final` is always 1.", "`final` ends at 0.90. <!-- check: final mean goal time 0.90 -->",
                "The tolerance is 0.1. <!-- code: PointGoalEnv(dim=1).tolerance == 0.1 -->",
                "The paper says so. <!-- paper: somewhere -->", "It is red. <!-- timing -->",
                "It is blue. <!-- seen: it -->", "Red for a > 0.", "Every state is a candidate."):
        assert len(problems(cells(bad), namespace)) == 1, bad
