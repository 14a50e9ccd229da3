import pytest

from rth_client.testing import running_server


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with running_server(tmp_path_factory.mktemp("rth")) as client:
        yield client
