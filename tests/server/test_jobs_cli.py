"""``fapl jobs submit | list | show | cancel`` against a real ``fapl serve``, on both
databases: a job submitted from a TOML file and options is queued with exactly that config;
the table shows its status, progress, heartbeat age and worker as a worker reports them;
cancel cancels. Bad input is refused with the field's name before anything is sent; a
service that is down, a wrong token and a rater's token are said plainly."""

from __future__ import annotations

import json
import re

import pytest

from fapl.cli import main

V = "/api/v1"


def jobs(capsys, *args: str) -> tuple[int, str, str]:
    """``fapl jobs ARGS`` (the command line's own entry point, in this process)."""
    code = main(["jobs", *args])
    out, err = capsys.readouterr()
    return code, out, err


def test_submit_list_show_cancel(service, tmp_path, capsys, fapl_cli):
    s, c, token_file = service
    auth = ["--url", s.base_url, "--token-file", str(token_file)]
    config = tmp_path / "job.toml"
    config.write_text(
        'preset = "fapl"\nhumans = 3\nlabels = 40\n'
        'rater = "service"\n[sac]\nhidden_sizes = [32, 32]\n'
    )
    # the real command line, as a subprocess: it prints the new job's id
    done = fapl_cli(
        "jobs", "submit", "fapl", *auth, "--config", str(config), "--humans", "4",
        "--episodes", "4000", "--raters-per-pair", "2",
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    job_id = int(done.stdout.strip())
    job = c.get(f"{V}/jobs/{job_id}").json()
    assert job["kind"] == "fapl" and job["status"] == "queued"
    assert job["config"] == {  # the file's fields, the options on top; nothing the worker sets
        "preset": "fapl",
        "humans": 4,
        "labels": 40,
        "rater": "service",
        "sac": {"hidden_sizes": [32, 32]},
        "episodes": 4000,
        "raters_per_pair": 2,
    }
    # A SAC option without a [sac] table: the job says only that; the worker's config fills
    # in TrainConfig's sac (the defaults --help shows), not SACConfig's own.
    code, out, _ = jobs(capsys, "submit", "sac", *auth, "--lr", "0.001", "--json")
    assert code == 0
    sac = json.loads(out)
    assert sac["config"]["sac"] == {"actor_lr": 0.001, "critic_lr": 0.001, "alpha_lr": 0.001}
    from trainer.config import TrainConfig

    assert TrainConfig.from_dict(sac["config"]).sac.tau == TrainConfig().sac.tau == 0.02

    code, out, _ = jobs(capsys, "list", *auth)
    assert code == 0
    head, *rows = out.splitlines()
    assert head.split() == ["id", "kind", "status", "progress", "heartbeat", "worker"]
    assert rows[0].split() == [str(sac["id"]), "sac", "queued", "—", "—", "—"]
    assert rows[1].split() == [str(job_id), "fapl", "queued", "—", "—", "—"]

    # a worker claims the job and reports a quarter done
    claim = c.post(f"{V}/jobs/claim", json={"worker": "w-cli", "kind": "fapl", "lease_s": 60})
    claimed = claim.json()["job"]
    beat = {"worker": "w-cli", "attempt": claimed["attempt"], "progress": 0.25, "lease_s": 60}
    assert c.post(f"{V}/jobs/{job_id}/heartbeat", json=beat).status_code == 200
    code, out, _ = jobs(capsys, "list", *auth, "--status", "running")
    assert code == 0
    (row,) = out.splitlines()[1:]
    assert re.fullmatch(rf"\s*{job_id}\s+fapl\s+running\s+25%\s+\d+ s ago\s+w-cli", row), row

    code, out, _ = jobs(capsys, "show", str(job_id), *auth)
    assert code == 0
    assert f"job {job_id} (fapl): running, attempt 1, progress 25%" in out
    assert re.search(r"worker:\s+w-cli, heartbeat \d+ s ago", out) and '"raters_per_pair": 2' in out

    code, out, _ = jobs(capsys, "cancel", str(job_id), *auth)
    assert code == 0 and f"job {job_id} is cancelled" in out
    assert c.get(f"{V}/jobs/{job_id}").json()["status"] == "cancelled"
    code, out, _ = jobs(capsys, "list", *auth, "--json")
    assert [j["status"] for j in json.loads(out)] == ["queued", "cancelled"]

    code, _, err = jobs(capsys, "cancel", "999", *auth)
    assert code == 1 and "job 999 does not exist" in err
    code, _, err = jobs(capsys, "show", "999", *auth)
    assert code == 1 and "job 999 does not exist" in err


@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)  # nothing reaches the database
def test_bad_input_is_refused_naming_the_field_and_nothing_is_queued(service, tmp_path, capsys):
    s, c, token_file = service
    auth = ["--url", s.base_url, "--token-file", str(token_file)]

    def refused(*args: str, files: dict[str, str] | None = None) -> str:
        for name, text in (files or {}).items():
            (tmp_path / name).write_text(text)
        code, out, err = jobs(capsys, "submit", *args, *auth)
        assert code == 2 and not out, (args, out, err)
        return err

    assert "TrainConfig.humans" in refused("sac", "--humans", "-3")
    assert "TrainConfig: unknown field(s) ['humnas']" in refused(
        "sac", "--config", str(tmp_path / "a.json"), files={"a.json": '{"humnas": 3}'}
    )
    assert "algo 'sac' in a job of kind 'fapl'" in refused(
        "fapl", "--config", str(tmp_path / "b.json"), files={"b.json": '{"algo": "sac"}'}
    )
    assert "out is set by the worker" in refused(
        "sac", "--config", str(tmp_path / "c.toml"), files={"c.toml": 'out = "/tmp/x"\n'}
    )
    assert "no valid TOML" in refused(
        "sac", "--config", str(tmp_path / "d.toml"), files={"d.toml": "humans = \n"}
    )
    assert "no JSON object" in refused(
        "sac", "--config", str(tmp_path / "e.json"), files={"e.json": "[1, 2]"}
    )
    assert "cannot read" in refused("sac", "--config", str(tmp_path / "missing.json"))
    assert "TrainConfig.episodes" in refused("fapl", "--episodes", "10")  # <= exploration
    assert c.get(f"{V}/jobs").json() == []  # nothing was queued
    with pytest.raises(SystemExit) as exit_:  # argparse: an unknown kind
        main(["jobs", "submit", "ppo", *auth])
    assert exit_.value.code == 2
    assert "invalid choice: 'ppo'" in capsys.readouterr().err


@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)  # auth: test_auth, on both
def test_a_service_down_or_a_wrong_token_is_said_plainly(service, tmp_path, capsys, monkeypatch):
    import socket

    s, c, token_file = service
    monkeypatch.delenv("FAPL_TOKEN", raising=False)
    code, _, err = jobs(capsys, "list", "--url", s.base_url)
    assert code == 2 and "no token: give --token-file or set FAPL_TOKEN" in err

    wrong = tmp_path / "wrong"
    wrong.write_text("fapl_not-a-token\n")
    code, _, err = jobs(capsys, "submit", "sac", "--url", s.base_url, "--token-file", str(wrong))
    assert code == 1 and "does not accept this token" in err, err

    rater = c.post(f"{V}/raters", json={"name": "rita", "role": "rater"}).json()["token"]
    monkeypatch.setenv("FAPL_TOKEN", rater)  # the environment's token, when no file is given
    code, _, err = jobs(capsys, "list", "--url", s.base_url)
    assert code == 1 and "jobs take an operator's or admin's token" in err, err
    assert c.get(f"{V}/jobs").json() == []

    with socket.socket() as sock:  # a port nobody listens on
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    auth = ["--url", f"http://127.0.0.1:{port}", "--token-file", str(token_file)]
    code, _, err = jobs(capsys, "cancel", "1", *auth)
    assert code == 1 and f"cannot reach the service at http://127.0.0.1:{port}" in err, err


def test_every_action_has_a_help(capsys):
    helps = {}
    for action in ("submit", "list", "show", "cancel"):
        with pytest.raises(SystemExit) as exit_:
            main(["jobs", action, "--help"])
        assert exit_.value.code == 0
        helps[action] = capsys.readouterr().out
        assert f"usage: fapl jobs {action}" in helps[action] and "--token-file" in helps[action]
    # submit: fapl train's options but those the worker sets (and the kind for --algo)
    assert "--episodes EPISODES" in helps["submit"] and "--lr" in helps["submit"]
    for worker_sets in ("--out", "--service-url", "--service-run", "--service-store", "--algo"):
        assert worker_sets + " " not in helps["submit"], worker_sets
