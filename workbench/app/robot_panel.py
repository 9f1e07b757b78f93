"""The Robot GUI: an always-visible STOP button (pinned at the top of the window and on Escape by
the page script, page_script.js), and the "Robot" folder.

The folder shows the bridge's status (and which browser has control), Plan (the Policy panel's
suggestion when it has one, else a demo primitive from the viewer's state; drawn in the scene, and
the folder says which), an Arm checkbox that must be ticked before "Run on robot", Recover (clears
the e-stop), Restart bridge, live joints, the motion's progress, its result and the insertion's
verdict. Callbacks are one line into ``RobotLink``; ``refresh()`` (called by the viewer a few times
a second) writes the link's state back into the controls.

The Arm checkbox is each browser's own (issue 17): a viser client-scope checkbox added to the shared
folder when a browser connects, so one browser's tick neither shows in nor arms another. Plan, Run
and STOP pass the clicking browser's id to the link.
"""

from __future__ import annotations

import math
from collections.abc import Callable

from sim.primitive import layout_config
from workbench.app.robot import DEMO_SOURCE, POLICY_SOURCE, RobotLink, demo_primitive, layout_refusal
from workbench.bridge.protocol import PrimitiveMessage
from workbench.bridge_messages import ring_message, rope_diameter_m, suggestion_message


class RobotPanel:
    def __init__(
        self, server, link: RobotLink, controller, on_plan=None, suggestion: Callable | None = None, layout: str = "arm"
    ):
        """``suggestion()`` gives the Policy panel's suggestion for the current scene, or None,
        decoded in ``layout`` (whose primitive, and so whose lift, Plan sends). In the paper layout
        Plan and Run refuse: its picker is not an arm."""
        self.refusal = layout_refusal(layout)
        self._primitive_config = layout_config(layout)
        self._server = server
        self._link = link
        self._controller = controller
        self._on_plan = on_plan
        self._suggestion = suggestion
        gui = server.gui
        # First in the panel and outside every folder, so collapsing folders never hides it.
        self.stop = gui.add_button(
            "STOP robot",
            color="red",
            icon=None,
            order=-100.0,
            hint="e-stop (key: Escape, whatever has focus): halts any motion at once; Recover clears it",
        )
        self.stop.on_click(lambda _: link.estop())  # from any browser, armed or not
        self._arms: dict[int, object] = {}
        """Each connected browser's own Arm checkbox, by viser client id."""
        with gui.add_folder("Robot") as self.folder:
            self.status = gui.add_markdown("starting...")
            self.restart = gui.add_button("Restart bridge", hint="stop the bridge process and start a new one")
            self.restart.on_click(lambda _: link.start_async())
            self.plan_button = gui.add_button(
                "Plan",
                hint="plan the policy's suggestion (or, without one, a demo primitive) on the bridge and draw it",
            )
            self.plan_button.on_click(lambda event: self.plan(event.client_id))
            self.plan_info = gui.add_markdown("no plan")
            self._arm_order = self.plan_info.order + 0.5
            self.run = gui.add_button(
                "Run on robot", color="orange", hint="execute the plan; needs Arm ticked in this browser"
            )
            self.run.on_click(lambda event: self._run(event.client_id))
            self.recover = gui.add_button("Recover", hint="clear the e-stop or a fault")
            self.recover.on_click(lambda _: link.recover())
            self.progress = gui.add_progress_bar(0.0)
            self.motion = gui.add_markdown("no motion")
            self.joints = gui.add_markdown("q: -")
            self.result = gui.add_markdown("result: -")
        self._disarms = link.disarms
        server.on_client_connect(self._add_arm)
        server.on_client_disconnect(self._drop_arm)
        for client in server.get_clients().values():
            self._add_arm(client)

    def _add_arm(self, client) -> None:
        """This browser's Arm checkbox, in the shared Robot folder between the plan and Run."""
        with self.folder:
            arm = client.gui.add_checkbox(
                f"Arm (this browser, #{client.client_id})",
                False,
                order=self._arm_order,
                hint="tick to confirm that the arm may move on this browser's Run; cleared after "
                "each run, a new plan, another browser acting, or 30 s",
            )
        arm.on_update(lambda _: self._link.set_armed(arm.value, client.client_id))
        self._arms[client.client_id] = arm

    def _drop_arm(self, client) -> None:
        """A browser that leaves takes its Arm tick with it."""
        self._arms.pop(client.client_id, None)
        self._link.set_armed(False, client.client_id)

    def scene_key(self) -> dict:
        """What a plan is bound to: the ring, the rope's material and the suggestion."""
        s = self._controller.state
        suggestion = self._suggestion() if self._suggestion is not None else None
        return {"ring": s.ring, "rope": s.material, "suggestion": suggestion}

    def primitive(self) -> tuple[PrimitiveMessage, str]:
        """The primitive Plan sends and where it comes from: the policy's suggestion when the Policy
        panel has one, else the demo primitive from the viewer's state."""
        suggestion = self._suggestion() if self._suggestion is not None else None
        diameter = rope_diameter_m(self._controller.state.material)  # the real hand checks its grasp by it
        if suggestion is not None:
            return suggestion_message(suggestion, self._primitive_config, diameter), POLICY_SOURCE
        s = self._controller.snapshot()
        return demo_primitive(s.positions_m[s.grasp_index], s.gripper_pose, diameter), DEMO_SOURCE

    def refused(self, action: str) -> bool:
        """In the paper layout: say that ``action`` is refused, and why; True if so."""
        if self.refusal is None:
            return False
        self._link._notify(f"{action} refused: {self.refusal}")
        self.refresh()
        return True

    def plan(self, client_id: int | None = None):
        if self.refused("Plan"):
            return None
        primitive, source = self.primitive()
        plan = self._link.make_plan(
            primitive,
            ring=ring_message(self._controller.state.ring),
            source=source,
            scene_key=self.scene_key(),
            client_id=client_id,
        )
        if self._on_plan is not None:
            self._on_plan()
        self.refresh()
        return plan

    def _run(self, client_id: int | None = None) -> None:
        if self.refused("Run on robot"):
            return
        self._link.run(client_id, self.scene_key())
        self.refresh()  # the Arm tick clears at once, refused or not

    @staticmethod
    def _set(handle, attr, value) -> None:
        """Assign only on change (each assignment is a message to every browser). Compared with the
        handle's own value, which a browser may have changed (the Arm tick)."""
        if getattr(handle, attr) != value:
            setattr(handle, attr, value)

    def refresh(self) -> None:
        link = self._link
        self._set(self.status, "content", link.status_line())
        plan = link.plan
        self._set(
            self.plan_info,
            "content",
            f"**{self.refusal}**"
            if self.refusal
            else "no plan"
            if plan is None
            else f"**{link.plan_source}**{_source_detail(link)}  \n"
            f"plan {plan.plan_id}: {len(plan.steps)} steps, {plan.duration_s:.1f} s "
            f"(planned in {1000 * plan.planning_time_s:.0f} ms)",
        )
        if link.disarms != self._disarms:  # only the link's own disarming is written back: the tick
            self._disarms = link.disarms  # is the user's, and a refresh racing it must not undo it
            for client_id, arm in list(self._arms.items()):
                if link.armed_by != client_id:
                    self._set(arm, "value", False)
        text, progress = link.motion_line()
        self._set(self.motion, "content", text)
        self._set(self.progress, "value", round(100.0 * progress, 1))
        self._set(self.joints, "content", link.joints_line())
        verdict = f"  \n**verdict: {link.verdict}**" if link.verdict else ""
        self._set(self.result, "content", f"result: {link.result}{verdict}")
        self._set(self.restart, "disabled", link.starting)


def _source_detail(link: RobotLink) -> str:
    """What the planned primitive is, in a few words (grasp and end pose, cm and degrees)."""
    prim = link.plan_primitive
    if prim is None:
        return ""
    g, e = prim["grasp_m"], prim["end"]["position_m"]
    where = (
        f": grasp at x {100 * g[0]:.1f} cm, end x {100 * e[0]:.1f} z {100 * e[2]:.1f} cm, "
        f"hand {math.degrees(prim['end']['hand_rotation_rad']):.0f}°"
    )
    return where + ("" if link.plan_source == POLICY_SOURCE else " (no suggestion: press Suggest in Policy)")
