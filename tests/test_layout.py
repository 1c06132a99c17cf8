"""The package layout is the architecture: checked from the source, not trusted to reviews.

1. Layers. `sdc_hil`'s packages are layers, lowest first:

       errors, fileio  ->  schema  ->  core  ->  bus  ->  runtime  ->  service | telemetry |
                                                                      calibration | experiments

   A module may import its own package and any layer below its own, never one above. A new
   top-level module (`sdc_hil/x.py`, not a package) is a shared utility like `fileio` (lowest
   layer) unless RANK says otherwise; a new package needs its rank in RANK. The four top
   packages are peers and may import each other, except `experiments`: only the entry point
   `sdc_hil/cli.py` imports it. Nothing imports `sdc_hil/cli.py`. `firmware_sim` (the drive and
   plant side) may use only what the two sides share: the error root, the bounded file reads
   and atomic writes of `fileio`, the YAML schema, the frame codec `sdc_hil/bus/frames.py` and
   the multicast bus `sdc_hil/bus/multicast.py`.
2. `firmware_sim` is reached only through `sdc_hil/bus/emulated.py` and `sdc_hil/experiments/`
   (and the tests).
3. The README's layout table names every package and module of `sdc_hil/` and `firmware_sim/`,
   and every path it names exists.

Imports are read with `ast` from every module: module level, inside functions, and under
`if TYPE_CHECKING:` (a typing-only import is still a dependency between the layers). Relative
imports are resolved against the importing module's package.
"""

from __future__ import annotations

import ast
import re
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("sdc_hil", "firmware_sim")

# Layer of each sdc_hil package (a top-level module counts as its own package). A module may
# import a package whose rank is lower than or equal to its own; equal ranks are peers.
RANK = {
    "sdc_hil.errors": 0,
    "sdc_hil.fileio": 0,
    "sdc_hil.schema": 1,
    "sdc_hil.core": 2,
    "sdc_hil.bus": 3,
    "sdc_hil.runtime": 4,
    "sdc_hil.service": 5,
    "sdc_hil.telemetry": 5,
    "sdc_hil.calibration": 5,
    "sdc_hil.experiments": 5,
    "sdc_hil.cli_args": 5,  # argument types of the top layer's command modules
    "sdc_hil.cli": 6,
}
ONLY_FROM_CLI = "sdc_hil.experiments"  # a peer of the top layer that only the entry point uses
ENTRY_POINT = "sdc_hil.cli"
# What firmware_sim may take from sdc_hil: the shared error root, schema and frame codec.
FIRMWARE_MAY_USE = ("sdc_hil.errors", "sdc_hil.fileio", "sdc_hil.schema", "sdc_hil.bus.frames",
                    "sdc_hil.bus.multicast")
# The only importers of firmware_sim inside sdc_hil (module names or package prefixes).
FIRMWARE_GATES = ("sdc_hil.bus.emulated", "sdc_hil.experiments")


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def modules() -> list[Path]:
    return sorted(p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py"))


def imports(path: Path) -> Iterator[str]:
    """Every module `path` imports, with relative imports resolved; `from p import x` yields
    p.x when x is a submodule of p and p otherwise."""
    name = module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
        if isinstance(node, ast.Import):
            yield from (alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            for alias in node.names:
                sub = f"{target}.{alias.name}"
                yield sub if _is_module(sub) else target


def _is_module(name: str) -> bool:
    path = ROOT.joinpath(*name.split("."))
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def edges() -> list[tuple[str, str]]:
    """(importer, imported) for every import of a project module, deduplicated."""
    found = set()
    for path in modules():
        importer = module_name(path)
        for target in imports(path):
            if target.split(".")[0] in PACKAGES:
                found.add((importer, target))
    return sorted(found)


def layer(name: str) -> str | None:
    """The sdc_hil package (layer) of `name`; None outside sdc_hil and for sdc_hil itself."""
    parts = name.split(".")
    if parts[0] != "sdc_hil" or len(parts) < 2:
        return None
    return ".".join(parts[:2])


def within(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def rank(package: str) -> int:
    if package in RANK:
        return RANK[package]
    path = ROOT.joinpath(*package.split("."))
    assert path.with_suffix(".py").is_file(), f"{package}: give the new package a rank in RANK"
    return 0  # a top-level utility module, as fileio


def layer_violations() -> list[tuple[str, str]]:
    bad = []
    for importer, target in edges():
        src, dst = layer(importer), layer(target)
        if importer.startswith("firmware_sim"):
            shared = any(within(target, p) for p in FIRMWARE_MAY_USE)
            if target.startswith("sdc_hil") and not shared:
                bad.append((importer, target))
            continue
        if src is None or dst is None or src == dst:
            continue
        if (rank(dst) > rank(src) or dst == ENTRY_POINT
                or (dst == ONLY_FROM_CLI and src != ENTRY_POINT)):
            bad.append((importer, target))
    return bad


def firmware_violations() -> list[tuple[str, str]]:
    return [(importer, target) for importer, target in edges()
            if importer.startswith("sdc_hil") and target.startswith("firmware_sim")
            and not any(within(importer, gate) for gate in FIRMWARE_GATES)]


def test_the_import_parser_sees_the_known_edges() -> None:
    # Guards the checks below against passing because nothing was parsed: a module-level, a
    # function-level and a relative import of the present tree.
    found = set(edges())
    assert ("sdc_hil.core.mpc", "sdc_hil.schema.controller") in found  # module level, absolute
    assert ("sdc_hil.core.mpc", "sdc_hil.core.cbf") in found  # relative
    assert ("sdc_hil.cli", "sdc_hil.experiments.cli") in found  # inside a function


def test_every_sdc_hil_package_has_a_layer() -> None:
    packages = {pkg for p in modules() if (pkg := layer(module_name(p))) is not None}
    unranked = sorted(p for p in packages - set(RANK)
                      if not ROOT.joinpath(*p.split(".")).with_suffix(".py").is_file())
    assert not unranked, f"give these packages a rank in RANK: {unranked}"


def test_layers_import_only_downwards() -> None:
    new = layer_violations()
    listing = "\n".join(f"  {a} -> {b}" for a, b in new)
    assert not new, f"imports against the layer order:\n{listing}"


def test_only_the_emulated_bus_and_the_experiments_import_firmware_sim() -> None:
    new = firmware_violations()
    assert not new, ("firmware_sim imported outside sdc_hil/bus/emulated.py and "
                     "sdc_hil/experiments/:\n" + "\n".join(f"  {a} -> {b}" for a, b in new))


# --- the README's layout table ------------------------------------------------------------------

def layout_table_paths() -> list[str]:
    """The backticked paths in the first column of the README's "## Layout" table."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    match = re.search(r"^## Layout\n(.*?)(?=^## )", text, re.M | re.S)
    assert match, "README.md has no '## Layout' section"
    paths = []
    for line in match.group(1).splitlines():
        if line.startswith("|") and not re.match(r"\|\s*(path|-+)\s*\|", line):
            first = line.split("|")[1]
            paths += re.findall(r"`([^`]+)`", first)
    assert paths, "the Layout section has no table"
    return paths


def test_the_layout_table_names_every_module_and_package() -> None:
    named = set(layout_table_paths())
    wanted = set()
    for path in modules():
        rel = path.relative_to(ROOT).as_posix()
        wanted.add(rel.removesuffix("__init__.py") if path.name == "__init__.py" else rel)
    missing = sorted(wanted - named)
    assert not missing, f"add to the README's layout table: {missing}"


def test_every_path_in_the_layout_table_exists() -> None:
    gone = [p for p in layout_table_paths() if not (ROOT / p).exists()]
    assert not gone, f"in the README's layout table but not in the tree: {gone}"


def test_the_layout_table_covers_the_other_top_level_directories() -> None:
    named = set(layout_table_paths())
    for directory in ("config/", "tools/", "tests/", "docs/"):
        assert directory in named, f"add {directory} to the README's layout table"
