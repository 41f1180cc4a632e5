"""The operator's and the admin's tabs: runs and jobs, learning curves, raters, export.

Both read and write only through the API with the signed-in person's token (the tabs are
built only for the roles that may use them, and the API checks again). They refresh
themselves every :data:`REFRESH_SECONDS` from the app's playback thread (the work runs on
the app's executor, never in that thread).
"""

from __future__ import annotations

import logging
import threading
from concurrent.futures import Executor
from datetime import UTC, datetime

import numpy as np

from envsim.scenarios import PRESETS
from server.client import ApiClient, ApiError, ApiUnreachable, ago

__all__ = ["RunsTab", "AdminTab", "CURVES", "REFRESH_SECONDS"]

log = logging.getLogger(__name__)

REFRESH_SECONDS = 3.0
#: The learning curves an operator watches: metric name → its title in the plots.
CURVES = {
    "success_rate": "success rate",
    "discomfort_frequency": "discomfort frequency",
    "reward_model_accuracy": "reward-model accuracy",
    "labels_used": "labels used",
}
#: The training kinds `fapl worker` runs (trainer.worker.TRAINING_KINDS; web never imports
#: trainer, a test keeps the two equal; its experiment-run jobs come from fapl experiment).
JOB_KINDS = ("sac", "fapl", "apl")


def _cell(value) -> str:
    text = "" if value is None else str(value)
    return text.replace("|", "/").replace("\n", " ")[:60]


class _Refreshing:
    """A tab that redraws itself every REFRESH_SECONDS on the executor, one at a time."""

    def __init__(self, executor: Executor) -> None:
        self._executor = executor
        self._since = REFRESH_SECONDS  # refresh at the first tick
        self._busy = threading.Lock()
        self.closed = False

    def tick(self, wall: float) -> None:
        self._since += wall
        if self._since >= REFRESH_SECONDS and not self.closed and not self._busy.locked():
            self._since = 0.0
            self._executor.submit(self._guarded_refresh)

    def _guarded_refresh(self) -> None:
        if not self._busy.acquire(blocking=False):
            return
        try:
            self.refresh()
        except (ApiError, ApiUnreachable) as exc:
            self.show_error(str(exc))
        except Exception:
            log.exception("web: refreshing %s failed", type(self).__name__)
        finally:
            self._busy.release()

    def refresh(self) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    def show_error(self, text: str) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    def close(self) -> None:
        self.closed = True


class RunsTab(_Refreshing):
    """Runs/jobs with status and progress, a launch form, cancel, live learning curves."""

    def __init__(self, client, api: ApiClient, executor: Executor) -> None:
        super().__init__(executor)
        self.client, self.api = client, api
        gui = client.gui
        self.table = gui.add_markdown("Loading runs ...")
        self.note = gui.add_markdown(" ")
        with gui.add_folder("Launch a training job"):
            # The main fields of trainer.config.TrainConfig, sent as the job's config.
            self.kind = gui.add_dropdown("Job kind", options=JOB_KINDS, initial_value=JOB_KINDS[0])
            self.reward = gui.add_dropdown(
                "Reward", options=("handcrafted", "entropy"), initial_value="handcrafted"
            )
            self.preset = gui.add_dropdown("Preset", options=tuple(PRESETS), initial_value="fapl")
            self.humans = gui.add_number("Humans", initial_value=5, min=0, max=30, step=1)
            self.episodes = gui.add_number("Episodes", initial_value=2000, min=1, step=1)
            self.demos = gui.add_number("Demonstrations", initial_value=100, min=0, step=1)
            # FAPL / APL: who labels (the service's raters, or the in-process synthetic one)
            self.rater = gui.add_dropdown(
                "Labels from", options=("service", "synthetic"), initial_value="service"
            )
            self.labels = gui.add_number("Labels", initial_value=500, min=1, step=1)
            self.exploration = gui.add_number(
                "Exploration episodes", initial_value=300, min=1, step=1
            )
            self.seed = gui.add_number("Seed", initial_value=0, min=0, step=1)
            launch = gui.add_button("Launch", color="green")
        with gui.add_folder("Cancel a job"):
            self.cancel_id = gui.add_number("Job id", initial_value=1, min=1, step=1)
            cancel = gui.add_button("Cancel job", color="red")
        with gui.add_folder("Learning curves"):
            self.run_id = gui.add_number("Run id", initial_value=1, min=1, step=1)
            self.plots = {
                name: gui.add_uplot(
                    data=(np.zeros(1), np.zeros(1)),
                    series=({"label": "step"}, {"label": title, "stroke": "#1f77b4"}),
                    title=title,
                    aspect=2.0,
                    # x is the run's environment step, not a time stamp (uPlot's default)
                    scales={"x": {"time": False}},
                )
                for name, title in CURVES.items()
            }
        self._points: dict[str, list[tuple[int, float]]] = {n: [] for n in CURVES}
        self._cursor = 0
        self._shown_run = None
        launch.on_click(lambda _e: self._executor.submit(self._launch))
        cancel.on_click(lambda _e: self._executor.submit(self._cancel))

    def show_error(self, text: str) -> None:
        self.note.content = f"Could not refresh: {text}"

    def refresh(self) -> None:
        jobs = self.api.list_jobs(limit=20)
        now = datetime.now(UTC)
        rows = [
            "| job | kind | status | progress | heartbeat | worker | message |",
            "|---|---|---|---|---|---|---|",
        ]
        for j in jobs:
            st = self.api.run_status(j.id)
            done = st.queries.get("closed", 0)
            total = sum(st.queries.values())
            progress = f"{st.judgements} labels, {done}/{total} pairs done"
            if j.progress is not None:
                progress = f"{100 * j.progress:.0f}% · {progress}"
            rows.append(
                f"| {j.id} | {_cell(j.kind)} | **{j.status}** | {progress} "
                f"| {ago(j.heartbeat_at, now)} | {_cell(j.worker)} | {_cell(j.message)} |"
            )
        self.table.content = "\n".join(rows) if jobs else "No runs yet: launch one below."
        self._refresh_curves()

    def _refresh_curves(self) -> None:
        run = int(self.run_id.value)
        if run != self._shown_run:
            self._shown_run, self._cursor = run, 0
            self._points = {n: [] for n in CURVES}
        try:
            points, self._cursor = self.api.metrics(run, after=self._cursor)
        except ApiError as exc:
            if exc.status == 404:
                return
            raise
        for p in points:
            if p.name in self._points:
                self._points[p.name].append((p.step, p.value))
        if points:
            with self.client.atomic():
                for name, plot in self.plots.items():
                    pts = sorted(self._points[name])
                    if pts:
                        xs, ys = zip(*pts, strict=True)
                        plot.data = (np.asarray(xs, float), np.asarray(ys, float))

    def _launch(self) -> None:
        kind = self.kind.value
        config = job_config(
            kind,
            preset=self.preset.value,
            humans=int(self.humans.value),
            episodes=int(self.episodes.value),
            seed=int(self.seed.value),
            reward=self.reward.value,
            demos=int(self.demos.value),
            rater=self.rater.value,
            labels=int(self.labels.value),
            exploration=int(self.exploration.value),
        )
        try:
            job = self.api.create_job(self.kind.value, config)
        except (ApiError, ApiUnreachable) as exc:
            self.note.content = f"Could not launch: {exc}"
            return
        self.note.content = f"Launched job {job.id} ({job.kind}); it is {job.status}."
        self._since = REFRESH_SECONDS

    def _cancel(self) -> None:
        job_id = int(self.cancel_id.value)
        try:
            job = self.api.cancel_job(job_id)
        except (ApiError, ApiUnreachable) as exc:
            self.note.content = f"Could not cancel job {job_id}: {exc}"
            return
        self.note.content = f"Job {job.id} is {job.status}."
        self._since = REFRESH_SECONDS


def job_config(
    kind: str,
    *,
    preset: str,
    humans: int,
    episodes: int,
    seed: int,
    reward: str,
    demos: int,
    rater: str,
    labels: int,
    exploration: int,
) -> dict:
    """The job config the launch form sends (trainer.config.TrainConfig fields)."""
    config: dict = {
        "algo": kind,
        "preset": preset,
        "humans": humans,
        "episodes": episodes,
        "seed": seed,
    }
    if kind == "sac":  # FAPL / APL learn their reward
        config["reward"] = reward
    if kind != "apl":  # APL starts without demonstrations
        config["demos"] = demos
    if kind != "sac":  # the reward learnt from preferences
        config["rater"] = rater
        config["labels"] = labels
    if kind == "fapl":  # the first third of the exploration into B, as the paper's 1,000/3,000
        config["exploration_episodes"] = exploration
        config["temporary_episodes"] = exploration // 3
    return config


class AdminTab(_Refreshing):
    """Raters and invite links, per-rater counts and agreement, the export download."""

    def __init__(self, client, api: ApiClient, executor: Executor, ui_url: str) -> None:
        super().__init__(executor)
        self.client, self.api, self.ui_url = client, api, ui_url.rstrip("/")
        gui = client.gui
        self.table = gui.add_markdown("Loading raters ...")
        self.note = gui.add_markdown(" ")
        with gui.add_folder("Invite a rater"):
            self.name = gui.add_text("Name", initial_value="")
            self.role = gui.add_dropdown(
                "Role", options=("rater", "operator", "admin"), initial_value="rater"
            )
            invite = gui.add_button("Create invite link", color="green")
            self.link = gui.add_markdown(" ")
        with gui.add_folder("Revoke access"):
            self.disable_id = gui.add_number("Rater id", initial_value=1, min=1, step=1)
            disable = gui.add_button("Disable rater", color="red")
        with gui.add_folder("Export"):
            self.table_kind = gui.add_dropdown(
                "Table", options=("judgements", "pairs"), initial_value="judgements"
            )
            self.format = gui.add_dropdown(
                "Format", options=("parquet", "jsonl"), initial_value="parquet"
            )
            download = gui.add_button("Download")
        invite.on_click(lambda _e: self._executor.submit(self._invite))
        disable.on_click(lambda _e: self._executor.submit(self._disable))
        download.on_click(lambda _e: self._executor.submit(self._download))

    def show_error(self, text: str) -> None:
        self.note.content = f"Could not refresh: {text}"

    def refresh(self) -> None:
        raters = self.api.list_raters()
        alpha, agreement = self.api.agreement()
        by_id = {a.rater_id: a for a in agreement}
        rows = [
            f"Krippendorff's α: **{'n/a' if alpha is None else f'{alpha:.3f}'}**",
            "",
            "| id | name | role | status | labels | agreement | gold |",
            "|---|---|---|---|---|---|---|",
        ]
        for r in raters:
            a = by_id.get(r.id)
            n = a.n_judgements if a else 0
            cons = (
                "" if a is None or a.consensus_agreement is None else f"{a.consensus_agreement:.2f}"
            )
            gold = (
                ""
                if a is None or a.gold_agreement is None
                else f"{a.gold_agreement:.2f} ({a.n_gold})"
            )
            status = "disabled" if r.disabled else "active"
            rows.append(
                f"| {r.id} | {_cell(r.name)} | {r.role} | {status} | {n} | {cons} | {gold} |"
            )
        self.table.content = "\n".join(rows)

    def invite_link(self, token: str) -> str:
        return f"{self.ui_url}/#token={token}"

    def _invite(self) -> None:
        name = self.name.value.strip()
        if not name:
            self.link.content = "Give the new rater a name first."
            return
        try:
            created = self.api.create_rater(name, self.role.value)
        except (ApiError, ApiUnreachable) as exc:
            self.link.content = f"Could not create {name!r}: {exc}"
            return
        self.link.content = (
            f"Invite link for **{created.rater.name}** ({created.rater.role}), shown once:  \n"
            f"`{self.invite_link(created.token)}`"
        )
        self._since = REFRESH_SECONDS

    def _disable(self) -> None:
        rater_id = int(self.disable_id.value)
        try:
            r = self.api.disable_rater(rater_id)
        except (ApiError, ApiUnreachable) as exc:
            self.note.content = f"Could not disable rater {rater_id}: {exc}"
            return
        self.note.content = f"Disabled {r.name!r}: their link no longer works."
        self._since = REFRESH_SECONDS

    def _download(self) -> None:
        try:
            content, name = self.api.export(self.table_kind.value, self.format.value)
        except (ApiError, ApiUnreachable) as exc:
            self.note.content = f"Could not export: {exc}"
            return
        self.client.send_file_download(name, content, save_immediately=True)
        self.note.content = f"Sent {name} ({len(content):,} bytes)."
