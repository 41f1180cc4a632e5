"""docker-compose.yml: the services exist, their commands are real `fapl` commands with real
flags, and the settings they pass are ones the service accepts; every variable it sets is
one the code reads, and docs/deploy.md documents exactly the variables the code reads."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

from fapl.cli import build_parser
from server.db.engine import normalise_url
from server.settings import Settings

REPO = Path(__file__).resolve().parents[1]
COMPOSE = REPO / "docker-compose.yml"
DEPLOY_DOC = REPO / "docs" / "deploy.md"


def _read_variables() -> dict[str, str]:
    """Every FAPL_* variable a deployed fapl program reads -> the module that reads it: the
    service's settings (declared once, in server.settings), and the few read elsewhere
    (each checked to be named in its module's source, so a rename fails here)."""
    import dataclasses
    import inspect

    import server.export.pseudonyms
    import trainer.preference.rate
    import trainer.worker

    out = {f.metadata["env"]: "server.settings" for f in dataclasses.fields(Settings)}
    for module, names in (
        (server.export.pseudonyms, ("FAPL_PSEUDONYM_SALT",)),
        (trainer.worker, ("FAPL_URL", "FAPL_TOKEN", "FAPL_STORE_DIR")),
        (trainer.preference.rate, ("FAPL_URL",)),
    ):
        source = inspect.getsource(module)
        for name in names:
            assert f'"{name}"' in source, f"{module.__name__} no longer reads {name}"
            out.setdefault(name, module.__name__)
    return out


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


def _env(service: dict) -> dict[str, str]:
    """The service's environment with ${VAR:-default} replaced by its default."""
    env = service.get("environment", {})
    return {k: re.sub(r"\$\{\w+:[-?]([^}]*)\}", r"\1", str(v)) for k, v in env.items()}


def _parse(command: list[str]):
    assert command[0] == "fapl", command
    return build_parser().parse_args(command[1:])


def test_services_and_volumes(compose):
    services = compose["services"]
    assert set(services) == {"db", "server", "ui", "trainer"}
    assert services["db"]["image"].startswith("postgres:")
    assert "healthcheck" in services["db"]
    assert services["server"]["depends_on"]["db"]["condition"] == "service_healthy"
    for name in ("server", "trainer"):
        for volume in services[name]["volumes"]:
            assert volume.split(":")[0] in compose["volumes"], volume
    build = services["server"]["build"]
    assert "pip install" in build["dockerfile_inline"]
    for package in ("fapl", "envsim", "trainer", "server", "web"):
        assert f"COPY {package} {package}" in build["dockerfile_inline"]


def test_server_command_is_fapl_serve_with_valid_settings(compose):
    server = compose["services"]["server"]
    args = _parse(server["command"])
    assert args.command == "serve" and args.handler.__name__ == "_serve"
    settings = Settings.from_args(args, environ=_env(server))
    assert normalise_url(settings.db_url).get_backend_name() == "postgresql"
    assert settings.host == "0.0.0.0"
    published = server["ports"][0].rsplit(":", 1)[1]
    assert int(published) == settings.api_port
    assert str(settings.store_dir) == "/data/store"
    # the healthcheck polls the unauthenticated readiness route on the same port
    assert f":{settings.api_port}/readyz" in " ".join(server["healthcheck"]["test"])


def test_ui_is_fapl_web_against_the_server(compose):
    ui, server = compose["services"]["ui"], compose["services"]["server"]
    args = _parse(ui["command"])
    assert args.command == "web" and args.host == "0.0.0.0"
    assert args.api == f"http://server:{server['ports'][0].rsplit(':', 1)[1]}"
    assert int(ui["ports"][0].rsplit(":", 1)[1]) == args.port
    assert ui["depends_on"]["server"]["condition"] == "service_healthy"
    # its healthcheck asks the UI's own page, on the port it serves
    assert f"http://127.0.0.1:{args.port}/" in " ".join(ui["healthcheck"]["test"])


def test_trainer_is_a_worker_behind_a_profile_with_a_shared_runs_volume(compose):
    trainer, server = compose["services"]["trainer"], compose["services"]["server"]
    assert trainer["profiles"] == ["trainer"]  # not started by a plain `docker compose up`
    args = _parse(trainer["command"])
    assert args.command == "worker" and args.handler.__module__ == "trainer.worker"
    assert args.url == f"http://server:{server['ports'][0].rsplit(':', 1)[1]}"
    mounts = dict(v.split(":", 1) for v in trainer["volumes"])
    assert mounts["runs"] == str(args.runs_dir)  # workers resume each other's checkpoints
    # the worker reads its token from FAPL_TOKEN, which compose refuses to leave empty
    assert "FAPL_TOKEN" in trainer["environment"]
    assert ":?" in trainer["environment"]["FAPL_TOKEN"]
    assert "FAPL_TOKEN" in Path(args.handler.__code__.co_filename).read_text()


def test_every_variable_compose_sets_is_one_the_code_reads(compose):
    read = _read_variables()
    for name, service in compose["services"].items():
        for var in service.get("environment", {}):
            if var.startswith("FAPL_"):
                assert var in read, f"service {name!r} sets {var}, which no fapl program reads"


def test_deploy_doc_lists_exactly_the_variables_the_code_reads():
    text = DEPLOY_DOC.read_text()
    read_section = text.split("## Environment variables", 1)[1].split("Variables of", 1)[0]
    documented = set(re.findall(r"^\| `(FAPL_\w+)` \|", read_section, flags=re.M))
    assert documented == set(_read_variables()), documented ^ set(_read_variables())
    # ...and every variable Compose substitutes in docker-compose.yml.
    compose_section = text.split("Variables of `docker-compose.yml`", 1)[1].split("\n## ", 1)[0]
    substituted = set(re.findall(r"\$\{(\w+)", COMPOSE.read_text()))
    assert substituted == set(re.findall(r"^\| `(\w+)` \|", compose_section, flags=re.M))


def test_the_server_healthcheck_is_readiness_and_both_routes_answer(compose, tmp_path):
    server = compose["services"]["server"]
    assert "/readyz" in " ".join(server["healthcheck"]["test"])
    from fastapi.testclient import TestClient

    from server.api import create_app
    from server.db import Database, upgrade

    db = Database(f"sqlite:///{tmp_path / 'c.sqlite3'}")
    upgrade(db)
    try:
        with TestClient(create_app(Settings.from_env({}), db=db)) as client:
            assert client.get("/healthz").json() == {"status": "ok"}
            assert client.get("/readyz").json() == {"status": "ok", "database": "ok"}
    finally:
        db.dispose()


@pytest.mark.skipif(
    shutil.which("docker") is None
    or subprocess.run(["docker", "compose", "version"], capture_output=True).returncode != 0,
    reason="docker compose is not installed here",
)
def test_docker_compose_accepts_the_file():
    out = subprocess.run(
        ["docker", "compose", "-f", str(COMPOSE), "config", "--quiet"],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0, out.stderr
