"""The numba options of every compiled function of the project (the planners' kernels, the graph helpers, the
junction gate's search): compiled on first use and cached on disk, no fast-math (the kernels give the numbers of
the numpy code they replaced, to the bit).

A compiled function carries the code of every compiled function it calls, from whatever module, but numba keys its
cache on the text of the function's own file only: after a change to ``plan/kernels/ellipse.py`` alone the ADMM's
cached ``solve_groups`` (in ``plan/kernels/admm.py``) would go on running the old collision rows, silently, in
every checkout where the sources change in place (an editable install after a pull, a developer's tree). So the
project's functions are cached with one stamp for all of them: the text of every project module that compiles
code (``project_stamp``). A change to any of them compiles them all again, once (about a minute and a half on
two cores)."""

from __future__ import annotations

import functools
import hashlib
from pathlib import Path

from numba.core import caching

JIT = {"cache": True, "nogil": True, "fastmath": False}

_ROOT = Path(__file__).resolve().parent


def project_stamp(root: Path = _ROOT) -> bytes:
    """A digest of the text of every module under ``root`` that compiles code (its text names ``njit``), with
    their paths: what the project's cached compiled functions are valid for."""
    digest = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        text = path.read_bytes()
        if b"njit" in text:
            digest.update(path.relative_to(root).as_posix().encode() + b"\0" + text + b"\0")
    return digest.digest()


_stamp = functools.lru_cache(maxsize=None)(project_stamp)


def in_project(py_file: str, root: Path = _ROOT) -> bool:
    """Whether the source file ``py_file`` is one of the project's modules."""
    try:
        return Path(py_file).resolve().is_relative_to(root)
    except (OSError, ValueError):
        return False


class _ProjectStamp:
    """A numba cache locator for the project's functions: the locator it extends, with ``project_stamp`` as the
    source's stamp; other files are left to numba's own locators."""

    def get_source_stamp(self):
        return _stamp()

    @classmethod
    def from_function(cls, py_func, py_file):
        if not in_project(py_file):
            return None
        return super().from_function(py_func, py_file)


def _locators() -> list[type]:
    """The project's locators, in numba's order of the ones they extend (a cache directory the user set, the
    source tree's ``__pycache__``, the user-wide cache)."""
    made = []
    for name in ("UserProvidedCacheLocator", "InTreeCacheLocator", "UserWideCacheLocator"):
        base = getattr(caching, name, None) or getattr(caching, "_" + name, None)
        if base is not None:
            made.append(type("Project" + name.lstrip("_"), (_ProjectStamp, base), {"__module__": __name__}))
    return made


def _install() -> bool:
    """Put the project's locators before numba's own; whether they are in place (a test holds it: a numba whose
    caching has another shape would leave the stale-cache hazard above unguarded)."""
    impl = getattr(caching, "CacheImpl", None) or getattr(caching, "_CacheImpl", None)
    classes = getattr(impl, "_locator_classes", None)
    if not isinstance(classes, list):
        return False

    def installed() -> bool:
        return any(isinstance(c, type) and issubclass(c, _ProjectStamp) for c in classes)

    if not installed():
        classes[:0] = _locators()
    return installed()


INSTALLED = _install()
