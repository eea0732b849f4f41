"""The code version in every stage key: which sources decide what a stage computes.

``code_version()`` is ``moenerf.__version__`` plus a hash of the source of every module the
stage runner (:mod:`pipelines.stages`) imports, transitively, within ``moenerf`` and
``pipelines``.  The modules are found by reading the sources, not by importing
them: the API process builds plans and their keys without torch.  What counts as an import:

* ``import a.b`` and ``from a.b import c`` anywhere in a module (function-level lazy imports
  too), relative ones resolved; ``c`` counts when it is a module itself;
* the packages above an imported module (their ``__init__`` runs on import);
* a string literal that is a dotted module path (``"moenerf.fields.tensorf:TensoRFField"``):
  how :mod:`moenerf.registry` names the families the core imports by name.

A list of files to remember went stale silently when a stage started importing a new module;
a walk can only err towards including too much (a needless re-run, never a stale cache hit).
:data:`KEY_NEUTRAL` names the modules the runner imports that store, track, plan or report but
compute nothing a stage returns (their imports are not followed through them); the report
stage is keyed by :func:`report_code_version` on top.  ``MOENERF_CODE_VERSION`` overrides
the whole thing (e.g. a deployment that pins one image tag).
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import os
import re
from pathlib import Path

STAGE_ENTRY = "pipelines.stages"
REPORT_ENTRY = "pipelines.report"
ROOT_PACKAGES = ("moenerf", "pipelines")
KEY_NEUTRAL = frozenset({
    "pipelines.cache",  # where outputs are stored
    "pipelines.code_version",  # this module
    "pipelines.config",  # composition and validation: their result is the hashed config itself
    "pipelines.graph",  # the plan and its keys
    "pipelines.report",  # keyed by report_code_version
    "pipelines.tracking",  # MLflow records
})


@functools.lru_cache(maxsize=None)
def _package_dir(top: str) -> Path | None:
    spec = importlib.util.find_spec(top)  # a top-level name: found, not imported
    if spec is None or not spec.submodule_search_locations:
        return None
    return Path(list(spec.submodule_search_locations)[0])


def module_file(name: str) -> Path | None:
    """The source file of module ``name`` in one of :data:`ROOT_PACKAGES` (None if none)."""
    parts = name.split(".")
    if parts[0] not in ROOT_PACKAGES:
        return None
    base = _package_dir(parts[0])
    if base is None:
        return None
    p = base.joinpath(*parts[1:])
    if (p / "__init__.py").is_file():
        return p / "__init__.py"
    if p.with_suffix(".py").is_file():
        return p.with_suffix(".py")
    return None


def _with_parents(name: str) -> list[str]:
    parts = name.split(".")
    return [".".join(parts[: i + 1]) for i in range(len(parts))]


_IMPORT = re.compile(
    r"^[ \t]*(?:from[ \t]+(\.*[\w.]*)[ \t]+import[ \t]+(\([^)]*\)|[^\n#;]*)|import[ \t]+([^\n#;]*))", re.M
)
_MODULE_STRING = re.compile(r"""["']((?:%s)(?:\.[A-Za-z_]\w*)*)(?::[\w.]+)?["']""" % "|".join(ROOT_PACKAGES))


def _names(text: str) -> list[str]:
    """``a.b as c, d`` or ``(x,\n y as z)`` -> the imported names (without aliases)."""
    out = []
    for part in text.strip().strip("()").replace("\\\n", " ").split(","):
        words = part.split()
        if words:
            out.append(words[0])
    return out


def imports_of(name: str, source: str) -> set[str]:
    """Modules (within :data:`ROOT_PACKAGES`, with their parent packages) that module ``name``
    with source ``source`` imports; see the module docstring for what counts.

    A line scan rather than ``ast`` (ten times faster, and every key computation pays it): an
    import statement quoted in a docstring counts too, which can only include a module more."""
    path = module_file(name)
    package = name if path is not None and path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for m in _IMPORT.finditer(source):
        if m.group(3) is not None:  # import a.b, c
            found.update(_names(m.group(3)))
            continue
        base, names = m.group(1), _names(m.group(2))
        level = len(base) - len(base.lstrip("."))
        if level:
            parts = package.split(".")
            anchor = parts[: len(parts) - level + 1]
            base = ".".join(anchor + ([base.lstrip(".")] if base.lstrip(".") else []))
        found.add(base)
        found.update(f"{base}.{n}" for n in names)
    found.update(m.group(1) for m in _MODULE_STRING.finditer(source))
    out: set[str] = set()
    for mod in found:
        for m in _with_parents(mod):
            if m.split(".")[0] in ROOT_PACKAGES and module_file(m) is not None:
                out.add(m)
    return out


def read_source(path: Path) -> bytes:
    """A module's bytes (one place to read them, so a test can stand in for an edit)."""
    return path.read_bytes()


def module_closure(entry: str, skip: frozenset[str] = KEY_NEUTRAL, roots: tuple[str, ...] = ROOT_PACKAGES) -> list[str]:
    """``entry`` and every module it imports transitively (sorted), not following ``skip``
    nor leaving the packages ``roots``."""
    seen: set[str] = set()
    todo = [m for m in _with_parents(entry) if module_file(m) is not None]
    while todo:
        name = todo.pop()
        if name in seen or (name in skip and name != entry) or name.split(".")[0] not in roots:
            continue
        seen.add(name)
        path = module_file(name)
        todo.extend(imports_of(name, read_source(path).decode("utf-8", errors="replace")) - seen)
    return sorted(seen)


def source_hash(modules: list[str]) -> str:
    """SHA-256 (16 hex digits) over the modules' names and sources, in name order."""
    h = hashlib.sha256()
    for name in sorted(modules):
        h.update(name.encode())
        h.update(b"\0")
        h.update(read_source(module_file(name)))
        h.update(b"\0")
    return h.hexdigest()[:16]


def package_version() -> str:
    import moenerf  # torch-free: the package's __init__ only documents and versions it

    return moenerf.__version__


def stage_code_hash() -> str:
    """The hash of the stage runner's import closure (uncached: see :func:`code_version`)."""
    return source_hash(module_closure(STAGE_ENTRY))


@functools.lru_cache(maxsize=None)
def _cached_stage_code_hash() -> str:
    return stage_code_hash()


def code_version() -> str:
    """``<moenerf version>+<hash of the stage runner's import closure>``, computed once a process."""
    pinned = os.environ.get("MOENERF_CODE_VERSION")
    if pinned:
        return pinned
    return f"{package_version()}+{_cached_stage_code_hash()}"


def report_code_hash() -> str:
    """The hash of :mod:`pipelines.report` and the ``pipelines`` modules it imports (not the
    stage runner nor ``moenerf``: those are in :func:`code_version` already)."""
    skip = (KEY_NEUTRAL - {REPORT_ENTRY}) | {STAGE_ENTRY}
    return source_hash(module_closure(REPORT_ENTRY, skip=skip, roots=("pipelines",)))


@functools.lru_cache(maxsize=None)
def report_code_version() -> str:
    """Part of the report stage's config, so a changed report is rewritten on the next run
    while every training and evaluation stage stays cached."""
    return report_code_hash()
