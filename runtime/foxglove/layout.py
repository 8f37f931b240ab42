"""``malc foxglove-layout [CONFIG]``: the Foxglove layout for an arm's trial files and live view.

Built with the ``foxglove-sdk`` package's own layout types (``foxglove.layouts``), for the
arm's joints (``arm.joints`` of CONFIG, the default config when none is given), and printed as
the JSON the Foxglove app imports (Layouts, Import from file). The layout for the packaged
two-joint arm ships as ``runtime/foxglove/malc-layout.json``. Panels:

- the 3D panel with the arm: a URDF layer reading ``/robot_description``, moved by ``/tf``, in
  the ``world`` frame;
- per joint, desired against measured angle (``/malc/desired.q[k]``, ``/joint_states``'s
  ``position`` of the joint, found by name);
- the tracking error ``qD - q`` per joint (``/malc/tracking.error``);
- per joint, the measured torque against its limit, both signs (``/joint_states``'s ``effort``,
  ``/malc/tracking.tau_limit``);
- the loop's lateness after each deadline (``/malc/timing.lateness_ns``) and overruns;
- the trial summaries: the last one in full (``/malc/trial``) and, over a run watched live, the
  maximum error per joint against the trial index.

The same topics and fields are in every trial file and in the live view, so one layout serves
both.
"""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Any

from runtime.logs import channels as ch

if TYPE_CHECKING:
    from runtime.config import RunConfig

PACKAGED_LAYOUT = "malc-layout.json"
COLORS = ("#4e98e2", "#f5774d", "#61cbff", "#b5e550", "#f7df71", "#d98ad4", "#7d7d7d")


def _joint(name: str) -> str:
    return f'{ch.JOINT_STATES}.joints[:]{{name=="{name}"}}'


def build_layout(config: RunConfig) -> str:
    """The layout JSON for ``config``'s arm (see the module docstring)."""
    import foxglove.layouts as fl

    from runtime.arm.robot import WORLD_FRAME, RobotModelError, robot_for

    joints = list(config.arm.joints)
    try:
        world = robot_for(config).world_frame
    except RobotModelError:
        world = WORLD_FRAME

    def color(k: int) -> str:
        return COLORS[k % len(COLORS)]

    def plot(
        title: str, series: list[fl.PlotSeries], y_label: str,
        x_axis: fl.PlotXAxisPath | None = None, x_label: str | None = None,
    ) -> fl.PlotPanel:
        return fl.PlotPanel(title=title, config=fl.PlotConfig(
            paths=series, y_axis_label=y_label, show_legend=True, legend_display="top",
            x_axis_val="custom" if x_axis is not None else None, x_axis_path=x_axis,
            x_axis_label=x_label))

    three_d = fl.ThreeDeePanel(title="arm", config=fl.ThreeDeeConfig(
        follow_tf=world,
        fixed_frame=world,
        layers={
            "malc-urdf": fl.BaseRendererUrdfLayerSettings(
                instance_id="malc-urdf", layer_id="foxglove.Urdf", label="arm (URDF)",
                source_type="topic", topic=ch.ROBOT_DESCRIPTION, control_mode="transforms",
                display_mode="auto"),
            "malc-grid": fl.BaseRendererGridLayerSettings(
                instance_id="malc-grid", layer_id="foxglove.Grid", label="grid",
                frame_id=world, size=2, divisions=20),
        },
    ))
    tracking = [
        plot(f"{name}: desired and measured (rad)", [
            fl.PlotSeries(value=f"{ch.DESIRED}.q[{k}]", label="desired", color="#7d7d7d",
                          line_style="dashed"),
            fl.PlotSeries(value=f"{_joint(name)}.position", label="measured", color=color(k)),
        ], "rad")
        for k, name in enumerate(joints)
    ]
    error = plot("tracking error qD - q (rad)", [
        fl.PlotSeries(value=f"{ch.TRACKING}.error[{k}]", label=name, color=color(k))
        for k, name in enumerate(joints)
    ], "rad")
    torque = [
        plot(f"{name}: torque and limit (N m)", [
            fl.PlotSeries(value=f"{_joint(name)}.effort", label="torque", color=color(k)),
            fl.PlotSeries(value=f"{ch.TRACKING}.tau_limit[{k}]", label="limit",
                          color="#e05050", line_style="dashed"),
            fl.PlotSeries(value=f"{ch.TRACKING}.tau_limit[{k}].@negative", label="-limit",
                          color="#e05050", line_style="dashed"),
        ], "N m")
        for k, name in enumerate(joints)
    ]
    lateness = plot("loop lateness after the deadline (ns)", [
        fl.PlotSeries(value=f"{ch.TIMING}.lateness_ns", label="lateness", color="#4e98e2"),
    ], "ns")
    per_trial = plot("max |e| per trial (rad)", [
        fl.PlotSeries(value=f"{ch.TRIAL}.max_error[{k}]", label=name, color=color(k),
                      x_value_path=f"{ch.TRIAL}.trial")
        for k, name in enumerate(joints)
    ], "rad", x_axis=fl.PlotXAxisPath(value=f"{ch.TRIAL}.trial"), x_label="trial")
    summary = fl.RawMessagesPanel(title="trial summary", config=fl.RawMessagesConfig(
        topic_path=ch.TRIAL, expansion="all"))

    def stack(panels: list[Any]) -> fl.SplitContainer:
        return fl.SplitContainer(direction="column", items=[
            fl.SplitItem(proportion=1, content=p) for p in panels])

    tabs = fl.TabContainer(tabs=[
        fl.TabItem(title="tracking", content=stack([*tracking, error])),
        fl.TabItem(title="torque", content=stack(torque)),
        fl.TabItem(title="loop and trials", content=stack([lateness, per_trial, summary])),
    ])
    layout = fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=1, content=three_d),
        fl.SplitItem(proportion=1, content=tabs),
    ]))
    # Indented, so that the shipped file reads (and diffs) well.
    return json.dumps(json.loads(layout.to_json()), indent=2)


def packaged_layout() -> str:
    """The shipped layout (the packaged two-joint arm)."""
    from importlib import resources

    return (resources.files("runtime.foxglove") / PACKAGED_LAYOUT).read_text()
