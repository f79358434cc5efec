"""Run records of the daemon (two real processes, scaled emulator clock): a whole procedure leaves
one run folder next to the journal, listed and shown by ``needlerig runs``."""
from __future__ import annotations

import json

import pytest
import yaml

from needlerig.procedure.journal import read_journal
from tests.hil.test_daemon_process import Rigged, run_cli, walk

pytestmark = pytest.mark.hil


def test_a_daemon_procedure_leaves_a_run_folder() -> None:
    rigged = Rigged(tcp_token="k" * 20)
    try:
        rigged.start_daemon()
        with rigged.client() as c:
            c.request("subscribe")
            st = walk(c)
        assert st["state"] == "done"
        # the record is written on entering done; the result plot by the done phase right after it
        rigged.daemon.terminate()
        root = rigged.dir / "runs"
        r = run_cli("runs", "--dir", str(root), "list", "--json")
        assert r.returncode == 0, r.stderr
        runs = json.loads(r.stdout)
        assert len(runs) == 1 and runs[0]["complete"] is True and runs[0]["state"] == "done"
        errors = runs[0]["errors_mm"]
        assert len(runs[0]["targets_mm"]) == 2 and all(e is not None and e < 1.0 for e in errors)
        folder = root / runs[0]["id"]
        for name in ("run.json", "report.json", "config.yaml", "journal.jsonl", "result.png", "plan.png"):
            assert (folder / name).is_file(), name
        assert len(list((folder / "frames").glob("*.png"))) >= 3  # calibration + a frame per target
        assert len(list(folder.glob("[0-9][0-9]_*.png"))) >= 3  # the overlays
        config = yaml.safe_load((folder / "config.yaml").read_text())
        assert config["control"]["token"] is None and config["procedure"]["closed_loop"] is True
        records = read_journal(folder / "journal.jsonl").records
        first = records[0]
        assert first.type == "transition" and first["trigger"] == "calibrate"
        assert records[-1].seq <= read_journal(rigged.journal).records[-1].seq
        assert json.loads((folder / "report.json").read_text())["turns"] == runs[0]["turns"]
        r = run_cli("runs", "--dir", str(root), "show", runs[0]["id"])
        assert r.returncode == 0 and "P1" in r.stdout and "tissue damage" in r.stdout
        r = run_cli("runs", "--config", str(rigged.config), "show", "19990101-000000")
        assert r.returncode == 2 and r.stderr.count("\n") == 1 and "unknown run '19990101-000000'" in r.stderr
        r = run_cli("runs", "--dir", str(rigged.dir / "nothing"), "list")
        assert r.returncode == 2 and "no run folder" in r.stderr
    finally:
        rigged.close()


def test_a_restarted_daemon_continues_its_open_run() -> None:
    rigged = Rigged()
    try:
        rigged.start_daemon()
        with rigged.client() as c:
            c.request("subscribe")
            walk(c, until="planned")
        rigged.daemon.kill9()
        rigged.start_daemon()
        with rigged.client() as c:
            c.request("subscribe")
            assert walk(c)["state"] == "done"
        rigged.daemon.terminate()
        runs = json.loads(run_cli("runs", "--config", str(rigged.config), "list", "--json").stdout)
        assert len(runs) == 1 and runs[0]["complete"] is True, runs
        records = read_journal(rigged.dir / "runs" / runs[0]["id"] / "journal.jsonl").records
        sessions = [r for r in read_journal(rigged.journal).records if r.type == "session"]
        assert len(sessions) == 2 and any(r.seq > sessions[1].seq for r in records)  # both daemons' records
        assert records[0]["trigger"] == "calibrate" and records[-1].seq > sessions[1].seq
        assert [r.seq for r in records] == list(range(records[0].seq, records[-1].seq + 1))
    finally:
        rigged.close()
