"""The import rules of docs/architecture.md, checked from the source."""

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGES = ("curate", "adapters", "filters", "manifests", "sharding", "train")
LEAVES = {"curate.sample", "curate.codecs", "curate.geometry"}


def project_imports(path: pathlib.Path) -> set[str]:
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        found.update(n for n in names if n.split(".")[0] in PACKAGES)
    return found


def modules():
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            yield ".".join(path.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__"), path


def _is_leaf(imported: str) -> bool:
    """A leaf module or a name from one (`from curate.codecs import X` gives `curate.codecs.X`)."""
    return any(imported == leaf or imported.startswith(leaf + ".") for leaf in LEAVES)


def allowed(module: str, imported: str) -> bool:
    top = module.split(".")[0]
    target_top = imported.split(".")[0]
    if module in LEAVES:
        return False
    if imported in ("curate.cli", "curate.run") and module not in ("curate.cli", "curate.run", "curate.executor"):
        return False
    if top in ("adapters", "filters", "manifests", "sharding"):
        return target_top == top or _is_leaf(imported)
    if top == "train":
        return target_top in ("train", "sharding") or _is_leaf(imported)
    if top == "curate":
        return target_top != "train"
    return True


@pytest.mark.parametrize("module, path", list(modules()), ids=lambda x: str(x))
def test_imports_respect_the_layering(module, path):
    bad = sorted(i for i in project_imports(path) if i != module and not allowed(module, i)
                 and not (module == "curate" and i.startswith("curate")))
    assert not bad, f"{module} imports {bad}"


def test_the_checker_catches_a_violation():
    assert not allowed("curate.sample", "curate.geometry")
    assert not allowed("adapters.synthetic", "manifests.schema")
    assert not allowed("train.model", "adapters.synthetic")
    assert not allowed("sharding.format", "curate.run")
    assert allowed("sharding.format", "curate.codecs")
    assert allowed("train.benchmarks", "curate.codecs.decode_depth_moge")
    assert not allowed("train.data", "curate.config.resolve")
