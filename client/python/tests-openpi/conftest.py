from importlib.metadata import version


def pytest_report_header(config):
    return f"openpi-client {version('openpi-client')}"
