"""Without the cluster extra, ``--ray`` says in one line what to install; nothing else
needs Ray."""

import sys

from clients.cli import main
from service.placement.ray_cluster import RAY_MISSING


def test_ray_missing_is_one_line_naming_the_extra(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray now raises ImportError
    argv = ["experiment", "--tasks", "FetchReach-v4", "--methods", "none", "--seeds", "0"]
    code = main([*argv, "--steps", "100", "--out", str(tmp_path / "g"), "--ray", "auto"])
    assert code != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"shepherd: error: {RAY_MISSING}"]
    assert "pip install -e '.[cluster]'" in RAY_MISSING
    assert not (tmp_path / "g" / "runs").exists()  # nothing started


def test_the_local_grid_never_imports_ray():
    import subprocess

    code = (
        "import sys; import service.runs.experiment, clients.cli.experiment, service.runner; "
        "print('ray' in sys.modules)"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "False"
