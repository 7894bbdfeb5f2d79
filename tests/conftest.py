import os
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads: no busy-waiting threads

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("POPESFM_SHARED_DATA", ROOT.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Path of ../shared/data (real evaluation data); the test is skipped when it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real evaluation data not found at {SHARED_DATA}")
    return SHARED_DATA


@pytest.fixture(scope="module")
def browser():
    """One headless chromium for the browser tests (skipped, with the reason, when there is none)."""
    from _browser import Browser, find_chromium

    path = find_chromium()
    if path is None:
        pytest.skip("no chromium installed (Debian package `chromium`; `make test-sysdeps` installs it as root)")
    try:
        b = Browser(binary=path)
    except (OSError, RuntimeError, TimeoutError) as exc:
        pytest.skip(f"chromium at {path} does not start headless here: {exc}")
    yield b
    b.close()


@pytest.fixture(scope="session")
def messy_run(tmp_path_factory):
    """One real `popesfm reconstruct` of a tiny scene whose folder holds every awkward input (tests/_messy.py)."""
    from _messy import messy_run as run

    return run(tmp_path_factory.mktemp("messy"))
