"""Repository-wide pytest settings.

Under CI (``CI`` set) hypothesis runs derandomized, so a red CI is always
reproducible; locally it explores new examples every run.

The whole run caches (e.g. baked fields) in a temporary folder, never in the
user's cache: ``$PCNL_CACHE_DIR`` is set for the session, so the node
processes that tests start inherit it.
"""

import os

import pytest
from hypothesis import settings

import assets

settings.register_profile("ci", derandomize=True, print_blob=True)
if os.environ.get("CI"):
    settings.load_profile("ci")


@pytest.fixture(scope="session", autouse=True)
def user_cache_in_a_temporary_folder(tmp_path_factory):
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(assets.CACHE_DIR_ENV, str(tmp_path_factory.mktemp("pcnl-cache")))
        yield
