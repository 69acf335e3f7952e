"""The package's layers run one way: errors ← model ← sim ← sysid ← commands (docs/api.md).

Every `import` of a dcjax module, at module level or inside a function, is read from the source
with `ast`, so a lazy import that reaches back up fails here too.
"""

import ast
import pathlib

import dcjax

PACKAGE = pathlib.Path(dcjax.__file__).parent
LAYERS = {"errors": 0, "model": 1, "sim": 2, "sysid": 3, "commands": 4}


def _layer(module: str) -> int | None:
    parts = module.split(".")
    if parts[0] != "dcjax" or len(parts) < 2:
        return None
    return LAYERS.get(parts[1])


def _imports(path: pathlib.Path):
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module == "dcjax":
                yield from (f"dcjax.{a.name}" for a in node.names)
            else:
                yield node.module
        elif isinstance(node, ast.Import):
            yield from (a.name for a in node.names)


def test_no_module_imports_a_layer_above_its_own():
    violations = []
    for path in sorted(PACKAGE.rglob("*.py")):
        own = _layer("dcjax." + ".".join(path.relative_to(PACKAGE).with_suffix("").parts))
        if own is None:                      # the top-level package re-exports every layer
            continue
        for module in _imports(path):
            target = _layer(module)
            if target is not None and target > own:
                violations.append(f"{path.relative_to(PACKAGE)} imports {module}")
    assert not violations, violations


def test_every_module_belongs_to_a_layer():
    top = {p.stem for p in PACKAGE.glob("*.py")} - {"__init__", "__main__"}
    assert top <= set(LAYERS), f"modules outside the layers: {sorted(top - set(LAYERS))}"
    folders = {p.name for p in PACKAGE.iterdir() if p.is_dir() and p.name != "__pycache__"}
    assert folders == set(LAYERS) - {"errors"}
