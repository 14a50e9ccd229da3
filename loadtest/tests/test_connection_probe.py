"""The connection probe against the real server: what it prints is what the
server did to the hostile connections."""

from rth_loadtest import connections


def test_the_probe_sees_refusals_timeouts_and_recovery(capsys):
    assert connections.main(["--connections", "12", "--max-connections", "8", "--timeout-secs", "1"]) == 0
    rows = {line.split(" | ")[0].lstrip("| "): line for line in capsys.readouterr().out.splitlines() if line.startswith("| ") and "---" not in line}
    assert "refused: HTTP/1.1 503" in rows["idle TCP (nothing sent)"]
    assert "HTTP/1.1 408 Request Timeout" in rows["stalled body (1 B/s of 1000)"]
    assert "refused: HTTP/2 GOAWAY" in rows["HTTP/2 preface trickled (1 B/s)"]
    for row in rows.values():
        if row.startswith("| scenario"):
            continue
        cells = [c.strip() for c in row.strip("|").split("|")]
        assert cells[4] == "0", f"connections left open: {row}"
        assert cells[6].startswith("200 "), f"/healthz did not recover: {row}"
