"""Helpers for the tests that check the numbers the docs quote (issue 28).

A page's text with its whitespace collapsed (a claim may wrap in the page), and numbers
formatted the way the pages write them. Used by tests/test_doc_numbers.py and by the test
files whose own computations a page quotes (tests/test_identify.py); it touches nothing but
the pages it reads.
"""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def page(name: str) -> str:
    """The page ``name`` (relative to the checkout), its whitespace collapsed."""
    return re.sub(r"\s+", " ", (ROOT / name).read_text(encoding="utf-8"))


def assert_shows(name: str, *claims: str) -> None:
    """Every claim is in the page: when a number changes, the failure names the page
    and the text it should now show."""
    text = page(name)
    missing = [c for c in claims if c not in text]
    assert not missing, f"{name} should show: {missing}"


def sci(x: float, digits: int = 2) -> str:
    """``x`` as the docs write it: ``digits`` significant digits, ``-1.1e-4`` (no padded
    exponent)."""
    mantissa, exponent = f"{x:.{digits - 1}e}".split("e")
    return f"{mantissa}e{int(exponent)}"


def joined(values, spec: str, sep: str = " / ") -> str:
    """``5.5416 / 30.3854``: the values, each formatted by ``spec``."""
    return sep.join(format(v, spec) for v in values)
