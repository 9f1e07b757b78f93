"""The Runs folder (issue 17 item 8): the page's recorded runs (Preview or robot), newest first,
to reopen and replay in the scene; what each run was (primitive, Preflight, verdict) and its files,
the ``.html`` of which plays offline. A file that cannot be read says why here; nothing else
changes."""

from __future__ import annotations

import pathlib
from collections.abc import Callable

from workbench.app.runs import RunFileError, list_runs, read_run

NO_RUNS = "(no runs yet)"


class RunsPanel:
    def __init__(self, server, runs_dir: pathlib.Path, replay: Callable):
        """``replay(run)`` plays a read ``runs.Run`` in the scene (the viewer's); False if refused."""
        self.runs_dir = pathlib.Path(runs_dir)
        self._replay = replay
        self._listing = False
        gui = server.gui
        with gui.add_folder("Runs", expand_by_default=False):
            self.where = gui.add_markdown(f"recorded Previews and robot runs, saved in `{self.runs_dir}`")
            self.choice = gui.add_dropdown("run", (NO_RUNS,), hint="a recorded run (newest first)")
            self.choice.on_update(lambda _: self.describe())
            self.replay_button = gui.add_button("Replay", hint="play the chosen run in the scene")
            self.replay_button.on_click(lambda _: self.replay())
            self.refresh_button = gui.add_button("Refresh list", hint="look for runs saved since")
            self.refresh_button.on_click(lambda _: self.refresh())
            self.info = gui.add_markdown("")
        self.refresh()

    def refresh(self, select: str | None = None) -> None:
        """Re-read the runs folder; choose ``select`` (a stem) if given."""
        names = list_runs(self.runs_dir)
        self._listing = True
        try:
            self.choice.options = tuple(names) or (NO_RUNS,)
            if select in names:
                self.choice.value = select
            elif self.choice.value not in names:
                self.choice.value = names[0] if names else NO_RUNS
        finally:
            self._listing = False
        self.replay_button.disabled = not names
        self.describe()

    def _read(self):
        name = self.choice.value
        if name == NO_RUNS:
            return None
        try:
            return read_run(self.runs_dir / f"{name}.npz")
        except RunFileError as err:
            self.info.content = f"**cannot replay**: {err}"
            return None

    def describe(self) -> None:
        if self._listing:
            return
        if self.choice.value == NO_RUNS:
            self.info.content = "no runs yet: a Preview or a robot run is recorded here when it ends"
            return
        run = self._read()
        if run is None:
            return
        m = run.meta
        pre = m.get("preflight")
        pre_text = (
            "no Preflight" if not pre else f"Preflight {100 * pre['success_rate']:.0f} % of {pre['scenes']} scenes"
        )
        files = ", ".join(
            f"`{run.name}{s}`" for s in (".npz", ".viser", ".html") if (self.runs_dir / f"{run.name}{s}").exists()
        )
        self.info.content = (
            f"**{m.get('kind')}**: {m.get('verdict') or 'no verdict'}  \n"
            f"{m.get('primitive', {}).get('source', '')} · {pre_text} · {run.frames} frames, "
            f"{run.t_s[-1]:.1f} s  \nfiles: {files} (the .html plays offline)"
        )

    def replay(self) -> bool:
        run = self._read()
        if run is None:
            return False
        return bool(self._replay(run))
