"""The compiled functions' disk cache is keyed on every compiled module of the project (``lmmcodrive.jit``)."""

from __future__ import annotations

from pathlib import Path

from lmmcodrive import jit
from lmmcodrive.plan import kernels


def test_the_project_locators_are_in_place_for_the_kernels():
    assert jit.INSTALLED
    locator = kernels.solve_groups._cache._impl._locator  # the ADMM's kernel, which calls into other files
    assert isinstance(locator, jit._ProjectStamp)
    assert locator.get_source_stamp() == jit.project_stamp()


def test_the_stamp_follows_every_compiled_module_and_only_those(tmp_path: Path):
    (tmp_path / "plan").mkdir()
    caller = tmp_path / "plan" / "caller.py"
    callee = tmp_path / "plan" / "callee.py"
    plain = tmp_path / "plain.py"
    caller.write_text("@nb.njit\ndef f(x):\n    return g(x)\n")
    callee.write_text("@nb.njit\ndef g(x):\n    return x + 1\n")
    plain.write_text("def h():\n    return 1\n")
    before = jit.project_stamp(tmp_path)
    assert jit.project_stamp(tmp_path) == before
    plain.write_text("def h():\n    return 2\n")
    assert jit.project_stamp(tmp_path) == before  # no compiled code there
    callee.write_text("@nb.njit\ndef g(x):\n    return x + 2\n")  # the caller's file is unchanged
    assert jit.project_stamp(tmp_path) != before


def test_files_outside_the_project_keep_numbas_locators(tmp_path: Path):
    assert jit.in_project(kernels.__file__)
    assert not jit.in_project(str(tmp_path / "elsewhere.py"))
    assert jit._locators()[0].from_function(None, str(tmp_path / "x.py")) is None
