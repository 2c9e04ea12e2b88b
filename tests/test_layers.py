"""The package's layers import only downward: domain -> env -> wvf -> parser -> agents ->
experiments -> cli, over a base of run files, configs and step counting."""

import ast
from pathlib import Path

import cerlla

LAYERS = [
    ("base", ("cerlla", "cerlla.config", "cerlla.io", "cerlla.plots", "cerlla.progress", "cerlla.steps",
              "cerlla.timing", "cerlla.training")),
    ("domain", ("cerlla.domain",)),
    ("env", ("cerlla.env",)),
    ("wvf", ("cerlla.wvf",)),
    ("parser", ("cerlla.parser",)),
    ("agents", ("cerlla.baseline", "cerlla.agents")),
    ("experiments", ("cerlla.trials", "cerlla.experiments", "cerlla.ablation")),
    ("cli", ("cerlla.cli", "cerlla.__main__")),
]
ROOT = Path(cerlla.__file__).parent


def layer_of(module: str) -> int:
    """The index in LAYERS of the longest prefix that names ``module`` or a package above it."""
    best, rank = -1, -1
    for i, (_, prefixes) in enumerate(LAYERS):
        for prefix in prefixes:
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > best:
                best, rank = len(prefix), i
    assert rank >= 0, f"{module} is in no layer: add it to LAYERS"
    return rank


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported(tree: ast.AST) -> list[tuple[str, int]]:
    """Every ``cerlla`` module imported anywhere in the tree (functions included), with its line."""
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names if a.name.split(".")[0] == "cerlla"]
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "cerlla":
            out.append((node.module, node.lineno))
    return out


def test_every_import_goes_down_the_layers():
    upward = []
    for path in sorted(ROOT.rglob("*.py")):
        module = module_name(path)
        for target, line in imported(ast.parse(path.read_text())):
            if layer_of(target) > layer_of(module):
                upward.append(f"{path.relative_to(ROOT.parent)}:{line}: {module} ({LAYERS[layer_of(module)][0]}) "
                              f"imports {target} ({LAYERS[layer_of(target)][0]})")
    assert not upward, "upward imports:\n" + "\n".join(upward)


def test_the_check_sees_an_upward_import():
    tree = ast.parse("def f():\n    from cerlla.cli import main\n")
    assert [layer_of(t) > layer_of("cerlla.env.vector") for t, _ in imported(tree)] == [True]
