import pytest

from rth_client.testing import running_server


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    # A generous queue-wait limit: on a slow or busy machine the tiny runs must not be
    # refused by admission control, which has tests of its own in server/tests.
    with running_server(tmp_path_factory.mktemp("rth"), ("--max-queue-wait-ms", "30000")) as client:
        yield client
