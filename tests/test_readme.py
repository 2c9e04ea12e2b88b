"""The README's Python quickstart runs as written and prints what its comments say."""

import contextlib
import io
import re
from pathlib import Path

from cerlla.domain.expression import SYMBOLS, evaluate, parse
from cerlla.wvf.checkpoint import load_wvf

README = Path(__file__).resolve().parent.parent / "README.md"


def quickstart() -> str:
    """The README's first Python block (load the WVFs, compose an expression, act in the env)."""
    return re.findall(r"```python\n(.*?)```", README.read_text(), re.S)[0]


def test_the_quickstart_runs_and_prints_its_commented_outcome():
    code = quickstart()
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        exec(compile(code, "README.md", "exec"), {"__name__": "__main__"})
    promised = re.search(r"^print\(.*\)\s+# (.+)$", code, re.M)
    assert promised is not None and printed.getvalue().strip() == promised.group(1).strip()


def test_the_quickstarts_expression_over_the_symbols_is_its_expression_over_the_words():
    """The comment's symbol form selects the goals the words do, under the shipped map (evaluation only)."""
    code = quickstart()
    words = re.search(r'parse\("([^"]+)"\)', code)
    symbols = re.search(r'# or over the symbols: "([^"]+)"', code)
    assert words is not None and symbols is not None
    assert evaluate(parse(symbols.group(1), SYMBOLS), load_wvf().symbol_map) == evaluate(parse(words.group(1)))
