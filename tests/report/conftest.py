"""The report tests use the LMM tests' scripted server and environment (a fake key, no user cache)."""

from tests.lmm.conftest import lmm_env, serve  # noqa: F401  (fixtures)
