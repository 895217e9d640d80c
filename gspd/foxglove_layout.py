"""The Foxglove layout for a rig, built with the SDK's layout API (`foxglove.layouts`): the 3-D
panel on the frames of `gspd.frames` (world fixed, following the base), the attitude error and the
command per axis as plots, and the daemon's mode as state transitions. `gspd foxglove --layout F`
writes it; users import the file once (Foxglove: Layouts → Import from file)."""

from __future__ import annotations

from .config import AXES


def layout(rig: str):
    import foxglove.layouts as fl

    topic = f'"gspd/{rig}/telemetry"'  # quoted: the topic has slashes and no leading one

    def plot(field: str, title: str):
        return fl.PlotPanel(title=title, config=fl.PlotConfig(
            paths=[fl.PlotSeries(value=f"{topic}.{field}[{i}]", label=f"{a} (rad)") for i, a in enumerate(AXES)]))

    modes = fl.StateTransitionsPanel(title="mode", config=fl.StateTransitionsConfig(
        paths=[fl.StateTransitionsSeries(value=f"{topic}.mode", label="mode")]))
    three = fl.ThreeDeePanel(title="gimbal (world → rig → base → platform; target: the reference)",
                             config=fl.ThreeDeeConfig(follow_tf="base", fixed_frame="world", follow_mode="follow-position"))
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=1, content=three),
        fl.SplitItem(proportion=1, content=fl.SplitContainer(direction="column", items=[
            fl.SplitItem(proportion=2, content=plot("error", "attitude error (measured − reference)")),
            fl.SplitItem(proportion=2, content=plot("command", "servo command")),
            fl.SplitItem(proportion=1, content=modes),
        ])),
    ]))


def layout_json(rig: str) -> str:
    return layout(rig).to_json()
