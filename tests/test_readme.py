"""The README's Python quickstart runs as written and prints what its comments say."""

import contextlib
import io
import re
import shlex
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


def readme_commands(text: str | None = None) -> list[list[str]]:
    """Every ``cerlla`` command line of the README's shell blocks, as argv after ``cerlla``:
    continuation lines joined, comments dropped, ``&&`` chains and redirections split off."""
    commands = []
    for block in re.findall(r"```bash\n(.*?)```", README.read_text() if text is None else text, re.S):
        for line in block.replace("\\\n", " ").splitlines():
            words = shlex.shlex(line, posix=True, punctuation_chars=True)
            words.whitespace_split, words.commenters = True, "#"
            argv: list[str] | None = None
            tokens = list(words) + ["&&"]
            for word, after in zip(tokens, tokens[1:] + [""]):
                if set(word) <= set("&|;<>()"):                  # an operator or a redirection ends a command
                    if argv:
                        commands.append(argv)
                    argv = None
                elif argv is not None and not (word.isdigit() and after[:1] in "<>"):   # the 2 of 2>&1
                    argv.append(word)
                elif word == "cerlla" or word.endswith("/bin/cerlla"):
                    argv = []
    return commands


def test_every_cerlla_command_the_readme_shows_is_one_the_command_line_takes():
    """Each parses and makes its command's config; an experiment's flags for its trials and an
    ablation's variants are checked as those commands check them before they start."""
    from cerlla.ablation import variant_names
    from cerlla.cli import build_parser
    from cerlla.config import config_from_args
    from cerlla.experiments import extra_args

    commands = readme_commands()
    assert len(commands) >= 20 and ["learn", "--out", "runs/learn"] in commands
    assert readme_commands("```bash\ncerlla learn --out r 2>&1 | tee log && cerlla tasks >> x\n```") == [
        ["learn", "--out", "r"], ["tasks"]]
    parser = build_parser()
    for argv in commands:
        try:
            args = parser.parse_args(argv)
            config = config_from_args(args._config_cls, args)
        except (SystemExit, ValueError) as err:
            raise AssertionError(f"the README's `cerlla {shlex.join(argv)}` is refused: {err}") from None
        try:
            if argv[0] == "ablation":
                variant_names(config)
            if argv[0] == "experiment":
                for agent in ("cerlla", "baseline"):
                    extra_args(config, agent)
        except ValueError as err:
            raise AssertionError(f"the README's `cerlla {shlex.join(argv)}` would stop at its start: {err}") from None


def test_the_agents_example_imports_what_it_uses():
    block = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)[1]
    imports = [line for line in block.splitlines() if line.startswith("from cerlla")]
    assert imports
    names: dict = {}
    exec("\n".join(imports), names)
    used = set(re.findall(r"\b([a-z_]+_agent)\(", README.read_text()))
    assert used and used <= names.keys()
