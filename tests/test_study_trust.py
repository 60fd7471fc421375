"""A study folder is untrusted input too (docs/security.md): its recorded spec cannot be edited
under finished runs, its plan's run ids cannot lead outside it, bad numeric options exit 2, and a
study started in the background (SIGINT ignored, as a non-interactive shell starts `cmd &`) still
stops on SIGINT."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from motionscale.cli import main
from motionscale.errors import ConfigError
from motionscale.study.folder import StudyFolder

TINY = Path(__file__).parent / "data" / "study_folder" / "tiny"


@pytest.fixture
def tiny(tmp_path) -> StudyFolder:
    """A copy of a finished tiny study (3 runs of one budget), its spec bound as `study run` binds it."""
    shutil.copytree(TINY, tmp_path / "tiny")
    folder = StudyFolder(tmp_path / "tiny")
    folder.bind(folder.spec())
    return folder


def test_an_edited_spec_is_refused_by_field(tiny, capsys):
    assert tiny.spec_record.exists()
    text = tiny.spec_file.read_text()
    assert "val_fraction = 0.25" in text
    tiny.spec_file.write_text(text.replace("val_fraction = 0.25", "val_fraction = 0.5"))
    with pytest.raises(ConfigError, match=r"edited since the study started .*data\.val_fraction"):
        tiny.spec()
    for command in (["study", "collect", str(tiny.root)], ["study", "report", str(tiny.root)]):
        assert main(command) == 2
        assert "data.val_fraction" in capsys.readouterr().err
    assert not tiny.runs_csv.exists()  # nothing was collected under the edited spec
    # `study run` without a spec takes the folder's, and refuses the same way.
    assert main(["study", "run", "--out", str(tiny.root), "--quiet"]) == 2
    assert "data.val_fraction" in capsys.readouterr().err


def test_an_unedited_spec_and_an_old_folder_without_a_record_load(tiny, tmp_path):
    assert tiny.spec().digest() == StudyFolder(TINY).spec().digest()
    tiny.spec_record.unlink()  # a folder made before the record: loads, and the next bind records it
    tiny.bind(tiny.spec())
    assert json.loads(tiny.spec_record.read_text())["digest"] == tiny.spec().digest()


@pytest.mark.parametrize("run_id", ["../../escaped", "/tmp/escaped", "a/b", ""])
def test_a_tampered_plan_cannot_lead_outside_the_folder(tiny, capsys, run_id):
    plan = json.loads(tiny.plan_file.read_text())
    plan["runs"][0]["id"] = run_id
    tiny.plan_file.write_text(json.dumps(plan))
    assert main(["study", "collect", str(tiny.root)]) == 2
    err = capsys.readouterr().err
    assert "run id" in err and "plan.json" in err and err.count("\n") == 1, err


def test_a_negative_bootstrap_exits_2(tiny, capsys):
    with pytest.raises(SystemExit) as stop:
        main(["study", "report", str(tiny.root), "--bootstrap", "-1"])
    assert stop.value.code == 2
    assert "--bootstrap" in capsys.readouterr().err


def test_a_study_started_with_sigint_ignored_stops_on_sigint(tmp_path):
    out = tmp_path / "study"
    proc = subprocess.Popen([sys.executable, "-m", "motionscale.cli", "study", "run", "--preset", "cpu-mini",
                             "--out", str(out), "--quiet"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    try:
        deadline = time.time() + 60
        while time.time() < deadline and not (out / "data" / "sumo").exists():
            time.sleep(0.1)
        time.sleep(1.0)  # inside the simulation, its worker processes running
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 130 and "interrupted" in err, err
