"""The desktop app's window: Open3D GUI panels and a viewport over an :class:`AppModel`.

The window holds no state of its own but widgets and the camera: each button calls a
model action (which runs a registry operator), and every tick the window takes in the
worker's progress and shows the model again when it changed. The viewport is a ray-cast
image (:mod:`cgen_tool.app.desktop.viewport`); the mouse orbits (left), pans (right or
Shift+left), zooms (wheel), and Ctrl+click picks "grasp here" points (Ctrl+drag paints them).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import open3d as o3d
import open3d.visualization.gui as gui

from cgen_tool.app.desktop import viewport
from cgen_tool.app.desktop.model import DEMO_OBJECTS, FINGERS, NUDGE_M, TURN_DEG, AppModel
from cgen_tool.core.presets import preset_names

PANEL_EM = 22              # width of the side panel, in font heights
DRAG_SCALE = 0.5           # the view renders at this scale while the mouse drags it
SIDES = ("right", "left", "either", "two")
SORT_KEYS = ("", "hold", "penetration", "fingers")
SHORTCUTS = (
    ("N / P", "next / previous sample"), ("K / D", "keep / discard the sample"),
    ("Ctrl+Z / Ctrl+Y", "undo / redo"), ("arrows, PgUp/PgDn", "nudge the hand 2 mm (X, Z / Y)"),
    ("Q / E", "turn the hand 5 deg about Y"), ("R", "re-solve the edited sample"),
    ("F / Home", "frame the object / reset the view"), ("H / W / C", "heat map / wireframe / part colours"),
    ("Ctrl+click / drag", "pick / paint 'grasp here' points"), ("Esc", "cancel the running job"),
)
MESH_FILTER = "*.obj *.ply *.stl *.off *.glb *.gltf *.usd *.usda *.usdc"


class AppWindow:
    """The window over ``model``; :meth:`tick` is what Open3D calls every frame."""

    def __init__(self, model: AppModel, width: int = 1400, height: int = 860) -> None:
        self.model = model
        self.app = gui.Application.instance
        self.window = self.app.create_window("cgen-tool", width, height)
        self.camera = viewport.OrbitCamera()
        self.pick = viewport.Picker()
        self.frames: list[np.ndarray] | None = None    # the selected sample's approach, a hand each
        self._frames_of: Any = None
        self._shown = (-1, None)                    # (model revision, camera state) last drawn
        self._drag: tuple[float, float] | None = None
        self._ctrl = False
        self._playing = False
        self.frames_drawn = 0
        self._listed = 0
        self._progress: tuple = ()
        em = self.window.theme.font_size
        self.em = em

        self.view = gui.ImageWidget()
        self.view.set_on_mouse(self._on_mouse)
        self.panel = gui.ScrollableVert(0.3 * em, gui.Margins(0.5 * em, 0.5 * em, 0.5 * em, 0.5 * em))
        self.message = gui.Label("Open an object (Asset) or a bundled one, then Generate.")
        self.bar = gui.ProgressBar()
        self.cancel_button = self._button("Cancel", self.model.cancel)
        for build in (self._asset_panel, self._generate_panel, self._samples_panel, self._view_panel,
                      self._region_panel, self._edit_panel, self._export_panel, self._sequence_panel,
                      self._help_panel):
            self.panel.add_child(build())
        for widget in (self.view, self.panel, self.bar, self.cancel_button, self.message):
            self.window.add_child(widget)
        self.window.set_on_layout(self._layout)
        self.window.set_on_key(self._on_key)
        self.window.set_on_tick_event(self.tick)
        self.window.set_on_close(self._on_close)
        self.refresh()

    # -- building ---------------------------------------------------------------------------
    def _button(self, text: str, action: Any) -> gui.Button:
        button = gui.Button(text)
        button.horizontal_padding_em, button.vertical_padding_em = 0.4, 0.1
        button.set_on_clicked(action)
        return button

    def _section(self, title: str, open_: bool = True) -> gui.CollapsableVert:
        section = gui.CollapsableVert(title, 0.25 * self.em, gui.Margins(0.5 * self.em, 0, 0, 0))
        section.set_is_open(open_)
        return section

    def _row(self, *widgets: gui.Widget) -> gui.Horiz:
        row = gui.Horiz(0.25 * self.em)
        for widget in widgets:
            row.add_child(widget)
        return row

    def _combo(self, items: tuple[str, ...], value: str, on_change: Any) -> gui.Combobox:
        combo = gui.Combobox()
        for item in items:
            combo.add_item(item or "(none)")
        combo.selected_index = items.index(value) if value in items else 0
        combo.set_on_selection_changed(lambda text, index: on_change(items[index]))
        return combo

    def _asset_panel(self) -> gui.Widget:
        section = self._section("Asset")
        self.object_label = gui.Label("no object")
        self.units = self._combo(("", "m", "cm", "mm", "in"), "", lambda v: self._reopen(units=v or None))
        self.up = self._combo(("", "y", "z", "-y", "-z"), "", lambda v: self._reopen(up=v or None))
        self.demo = self._combo(DEMO_OBJECTS, DEMO_OBJECTS[0], lambda v: None)
        self.recent = gui.Combobox()
        self.recent.set_on_selection_changed(self._open_recent)
        section.add_child(self._row(self._button("Open...", self._open_dialog), self.recent))
        section.add_child(self._row(self.demo, self._button("Open bundled", self._open_demo)))
        section.add_child(self._row(gui.Label("units"), self.units, gui.Label("up"), self.up))
        section.add_child(self.object_label)
        return section

    def _generate_panel(self) -> gui.Widget:
        s = self.model.settings
        section = self._section("Generate")
        self.side = self._combo(SIDES, s.side, lambda v: setattr(s, "side", v))
        self.samples_edit = gui.NumberEdit(gui.NumberEdit.INT)
        self.samples_edit.set_limits(1, 200)
        self.samples_edit.int_value = s.samples
        self.samples_edit.set_on_value_changed(lambda v: setattr(s, "samples", int(v)))
        self.seed_edit = gui.NumberEdit(gui.NumberEdit.INT)
        self.seed_edit.set_limits(0, 2**31 - 1)
        self.seed_edit.int_value = s.seed
        self.seed_edit.set_on_value_changed(lambda v: setattr(s, "seed", int(v)))
        self.preset = self._combo(tuple(preset_names("solver")), s.preset, lambda v: setattr(s, "preset", v))
        self.lock = self._combo(("", "contact", "contact+part"), s.lock or "",
                                lambda v: setattr(s, "lock", v or None))
        self.model_edit = gui.TextEdit()
        self.model_edit.placeholder_text = "shipped model"
        self.model_edit.text_value = s.model or ""
        self.model_edit.set_on_value_changed(lambda v: setattr(s, "model", v.strip() or None))
        self.generate_button = self._button("Generate", self.model.generate)
        section.add_child(self._row(gui.Label("side"), self.side, gui.Label("samples"), self.samples_edit))
        section.add_child(self._row(gui.Label("seed"), self.seed_edit, gui.Label("solver"), self.preset))
        section.add_child(self._row(gui.Label("lock"), self.lock))
        section.add_child(self._row(gui.Label("model"), self.model_edit))
        section.add_child(self.generate_button)
        return section

    def _samples_panel(self) -> gui.Widget:
        section = self._section("Samples")
        self.sort = self._combo(SORT_KEYS, "", lambda v: self.refresh())
        self.sample_list = gui.ListView()
        self.sample_list.set_max_visible_items(8)
        self.sample_list.set_on_selection_changed(self._on_pick_sample)
        section.add_child(self._row(gui.Label("sort by"), self.sort))
        section.add_child(self.sample_list)
        section.add_child(self._row(self._button("Keep", lambda: self.model.mark("keep")),
                                    self._button("Discard", lambda: self.model.mark("discard")),
                                    self._button("<", lambda: self.model.step(-1)),
                                    self._button(">", lambda: self.model.step(1))))
        section.add_child(self._row(self._button("Undo", self.model.undo), self._button("Redo", self.model.redo)))
        return section

    def _view_panel(self) -> gui.Widget:
        v = self.model.view
        section = self._section("Viewport")
        self.heat = gui.Checkbox("contact heat map")
        self.heat.set_on_checked(lambda on: self._set_view("heat_map", on))
        self.parts = gui.Checkbox("hand part colours")
        self.parts.set_on_checked(lambda on: self._set_view("part_colours", on))
        self.wire = gui.Checkbox("wireframe")
        self.wire.set_on_checked(lambda on: self._set_view("wireframe", on))
        self.opacity = gui.Slider(gui.Slider.DOUBLE)
        self.opacity.set_limits(0.1, 1.0)
        self.opacity.double_value = v.object_opacity
        self.opacity.set_on_value_changed(lambda value: self._set_view("object_opacity", float(value)))
        self.timeline = gui.Slider(gui.Slider.DOUBLE)
        self.timeline.set_limits(0.0, 1.0)
        self.timeline.double_value = v.time
        self.timeline.set_on_value_changed(lambda value: self._set_view("time", float(value)))
        section.add_child(self._row(self.heat, self.parts))
        section.add_child(self.wire)
        section.add_child(self._row(gui.Label("object opacity"), self.opacity))
        section.add_child(self._row(gui.Label("approach"), self.timeline,
                                    self._button("Play", self._play)))
        section.add_child(self._row(self._button("Frame", self.frame_object), self._button("Reset", self.reset_view)))
        return section

    def _region_panel(self) -> gui.Widget:
        section = self._section("Region (grasp here)", open_=False)
        self.region_label = gui.Label("Ctrl+click the object to pick points")
        self.brush = gui.Slider(gui.Slider.DOUBLE)
        self.brush.set_limits(0.5, 10.0)
        self.brush.double_value = self.model.settings.region_radius_cm
        self.brush.set_on_value_changed(lambda value: self._set_setting("region_radius_cm", float(value)))
        section.add_child(self.region_label)
        section.add_child(self._row(gui.Label("brush cm"), self.brush))
        section.add_child(self._row(self._button("Clear", self.model.clear_region),
                                    self._button("Show holding", self._filter_region)))
        return section

    def _edit_panel(self) -> gui.Widget:
        section = self._section("Edit", open_=False)
        self.finger = self._combo(FINGERS, FINGERS[0], lambda v: None)
        self.edit_side = self._combo(("right", "left"), self.model.edit_side,
                                     lambda v: setattr(self.model, "edit_side", v))
        step = np.radians(10.0)
        section.add_child(self._row(gui.Label("two-hand pair: edit the"), self.edit_side, gui.Label("hand")))
        section.add_child(self._row(gui.Label("move"), *[
            self._button(text, lambda d=d: self.model.nudge(np.asarray(d) * NUDGE_M))
            for text, d in (("-X", (-1, 0, 0)), ("+X", (1, 0, 0)), ("-Y", (0, -1, 0)), ("+Y", (0, 1, 0)),
                            ("-Z", (0, 0, -1)), ("+Z", (0, 0, 1)))]))
        section.add_child(self._row(gui.Label("turn"), *[
            self._button(text, lambda a=a, s=s: self.model.turn(a, s * TURN_DEG))
            for text, a, s in (("Y-", (0, 1, 0), -1), ("Y+", (0, 1, 0), 1), ("X-", (1, 0, 0), -1),
                               ("X+", (1, 0, 0), 1))]))
        section.add_child(self._row(self.finger,
                                    self._button("curl", lambda: self.model.bend(self._finger(), step)),
                                    self._button("open", lambda: self.model.bend(self._finger(), -step)),
                                    self._button("spread", lambda: self.model.bend(self._finger(), 0, step / 2))))
        section.add_child(self._button("Re-solve", self.model.resolve))
        return section

    def _export_panel(self) -> gui.Widget:
        s = self.model.settings
        section = self._section("Export")
        presets = tuple(preset_names("export"))
        self.export_preset = self._combo(presets, s.export_preset, lambda v: setattr(s, "export_preset", v))
        self.stage_format = self._combo(("usda", "usdc"), s.stage_format, lambda v: setattr(s, "stage_format", v))
        self.mesh_format = self._combo(("obj", "ply", "glb"), s.mesh_format, lambda v: setattr(s, "mesh_format", v))
        self.previews = gui.Checkbox("previews")
        self.previews.checked = s.previews
        self.previews.set_on_checked(lambda on: setattr(s, "previews", bool(on)))
        self.out_edit = gui.TextEdit()
        self.out_edit.text_value = s.out
        self.out_edit.set_on_value_changed(lambda v: setattr(s, "out", v.strip() or "out/app"))
        self.export_button = self._button("Export kept samples", lambda: self.model.export())
        section.add_child(self._row(gui.Label("preset"), self.export_preset, self.stage_format, self.mesh_format))
        section.add_child(self._row(gui.Label("folder"), self.out_edit))
        section.add_child(self._row(self.previews, self.export_button))
        return section

    def _sequence_panel(self) -> gui.Widget:
        section = self._section("Sequence (two hands)", open_=self.model.sequence is not None)
        self.sequence_label = gui.Label("no sequence")
        self.frame_slider = gui.Slider(gui.Slider.INT)
        self.frame_slider.set_limits(0, 1)
        self.frame_slider.set_on_value_changed(lambda value: self.model.set_frame(int(value)))
        section.add_child(self._row(self._button("Open sequence...", self._open_sequence_dialog),
                                    self._button("Clean up", self.model.clean_up_sequence),
                                    self._button("Export stage", self._export_sequence)))
        section.add_child(self._row(self._button("Generate the other hand", self.model.generate_other_hand)))
        section.add_child(self.sequence_label)
        section.add_child(self._row(gui.Label("frame"), self.frame_slider))
        return section

    def _help_panel(self) -> gui.Widget:
        section = self._section("Keyboard", open_=False)
        grid = gui.VGrid(2, 0.25 * self.em)
        for keys, what in SHORTCUTS:
            grid.add_child(gui.Label(keys))
            grid.add_child(gui.Label(what))
        section.add_child(grid)
        return section

    # -- layout and drawing -------------------------------------------------------------------
    def _layout(self, context: gui.LayoutContext) -> None:
        r = self.window.content_rect
        panel_w = int(PANEL_EM * self.em)
        status_h = int(2.2 * self.em)
        self.view.frame = gui.Rect(r.x, r.y, r.width - panel_w, r.height - status_h)
        self.panel.frame = gui.Rect(r.get_right() - panel_w, r.y, panel_w, r.height - status_h)
        # the status line: progress bar, Cancel, then the message across the rest of the width
        em, top = int(self.em), r.get_bottom() - status_h
        self.bar.frame = gui.Rect(r.x + em // 2, top + int(0.8 * em), 12 * em, int(0.6 * em))
        cancel_w = self.cancel_button.calc_preferred_size(context, gui.Widget.Constraints()).width
        self.cancel_button.frame = gui.Rect(r.x + 13 * em, top + em // 4, cancel_w, status_h - em // 2)
        left = r.x + 14 * em + cancel_w
        self.message.frame = gui.Rect(left, top + em // 2, r.get_right() - left - em // 2, status_h - em // 2)
        self._shown = (-1, None)

    def view_size(self, scale: float = 1.0) -> tuple[int, int]:
        frame = self.view.frame
        return max(32, int(frame.width * scale)), max(32, int(frame.height * scale))

    def draw(self, scale: float = 1.0) -> np.ndarray:
        """Render the viewport now (at ``scale`` of its size) and show it; the image."""
        selected = self.model.samples[self.model.selected] if self.model.selected is not None else None
        if self.model.view.time < 1.0 and selected is not None and self._frames_of is not selected:
            self._frames_of = selected     # the approach is skinned only once the timeline is used
            self.frames = viewport.approach_frames(self.model)
        image = viewport.render_view(self.model, self.camera, *self.view_size(scale), frames=self.frames)
        self.view.update_image(o3d.geometry.Image(np.ascontiguousarray(image)))
        self.frames_drawn += 1
        return image

    def _camera_state(self) -> tuple:
        c = self.camera
        return (tuple(np.round(c.target, 6)), round(c.distance, 6), round(c.azimuth_deg, 3), round(c.elevation_deg, 3))

    def tick(self) -> bool:
        """Once per frame: the worker's news in, the widgets and the view out when they changed.
        A failure shows as the message line; the window goes on."""
        try:
            return self._tick()
        except Exception as exc:
            from cgen_tool.core.errors import error_line

            self.model.message = error_line(exc)
            self.message.text = self.model.message
            self._shown = (self.model.revision, self._camera_state())
            return True

    def _tick(self) -> bool:
        ended = self.model.poll()
        if self._playing:
            self.model.view.time = min(1.0, self.model.view.time + 0.04)
            self._playing = self.model.view.time < 1.0
            self.model.revision += 1
        progress = (*self.model.progress, self.model.busy)
        moved = progress != self._progress
        if moved:
            self._progress = progress
            fraction, text, busy = progress
            self.bar.value = fraction
            self.cancel_button.enabled = busy
            if busy and text:
                self.message.text = text
        state = (self.model.revision, self._camera_state())
        if state == self._shown and not ended:
            return moved   # redraw the window only for news: the solver gets the cores
        self.refresh()
        if ended:   # the results' widgets now, their picture next tick: no tick does both
            return True
        self.draw(DRAG_SCALE if self._drag is not None else 1.0)
        self._shown = (self.model.revision, self._camera_state())
        return True

    def refresh(self) -> None:
        """Every widget from the model."""
        m = self.model
        self.object_label.text = m.object_line or "no object"
        self.recent.clear_items()
        for path in m.settings.recent:
            self.recent.add_item(Path(path).name)
        if m.settings.recent:
            self.recent.selected_index = 0
        key = SORT_KEYS[self.sort.selected_index]
        order = m.order(key, descending=key == "fingers")
        self._order = order
        items = []
        for k in order:
            s = m.samples[k]
            mark = {"keep": "[keep] ", "discard": "[x] "}.get(s.mark, "")
            fingers = s.score("fingers")
            touching = "- fingers" if fingers != fingers else f"{int(fingers)} finger{'' if fingers == 1 else 's'}"
            hands = "R+L" if s.partner is not None else s.grasp.side[0].upper()
            between = f"  hands {_number(s.score('hands'))} cm3" if s.partner is not None else ""
            items.append(f"{mark}{k:02d} {hands}  drop {_number(s.score('hold'))} cm  pen "
                         f"{_number(s.score('penetration'))} cm3{between}  {touching}{'  edited' if s.edited else ''}")
        if len(items) != self._listed:      # the list's height follows its items at the next layout
            self._listed = len(items)
            self.window.set_needs_layout()
        self.sample_list.set_items(items)
        if m.selected is not None and m.selected in order:
            self.sample_list.selected_index = order.index(m.selected)
        s = m.settings   # the Generate panel shows the settings, whoever changed them
        self.samples_edit.int_value, self.seed_edit.int_value = s.samples, s.seed
        for combo, items, value in ((self.side, SIDES, s.side), (self.preset, tuple(preset_names("solver")), s.preset)):
            if value in items:
                combo.selected_index = items.index(value)
        self.heat.checked, self.parts.checked, self.wire.checked = (m.view.heat_map, m.view.part_colours,
                                                                    m.view.wireframe)
        self.timeline.double_value = m.view.time
        self.region_label.text = (f"{len(m.region)} points picked: {m.region_text()}" if m.region
                                  else "Ctrl+click the object to pick points")
        if m.sequence is not None:
            self.sequence_label.text = f"{m.sequence_path.name}: frame {m.frame + 1} of {m.sequence.frames}"
            self.frame_slider.set_limits(0, max(1, m.sequence.frames - 1))
            self.frame_slider.int_value = m.frame
        self.generate_button.enabled = self.export_button.enabled = not m.busy
        if not m.busy:
            self.message.text = m.message or self.message.text

    # -- actions ----------------------------------------------------------------------------
    def frame_object(self) -> None:
        """Frame the object and the selected hand (or the object alone)."""
        if self.model.object is None:
            return
        v = self.model.object.vertices
        if self.model.selected is not None:
            for grasp in self.model.samples[self.model.selected].grasps:
                v = np.concatenate([v, self.model.hand(grasp.side).skin_grasp(grasp).vertices[0].numpy()])
        centre = 0.5 * (v.min(0) + v.max(0))
        w, h = self.view_size()
        self.camera.frame(centre, float(np.linalg.norm(v - centre, axis=1).max()), w / h)

    def reset_view(self) -> None:
        self.camera = viewport.OrbitCamera()
        self.frame_object()

    def _set_view(self, name: str, value: Any) -> None:
        setattr(self.model.view, name, value)
        self.model.revision += 1

    def _set_setting(self, name: str, value: Any) -> None:
        setattr(self.model.settings, name, value)
        self.model.revision += 1

    def _finger(self) -> str:
        return FINGERS[self.finger.selected_index]

    def _play(self) -> None:
        self.model.view.time, self._playing = 0.0, True

    def _reopen(self, **change: Any) -> None:
        if self.model.object_path is not None:
            units = change.get("units", self.model.units)
            up = change.get("up", self.model.up)
            self.model.open_object(self.model.object_path, units=units, up=up)
            self.frame_object()

    def _open_recent(self, text: str, index: int) -> None:
        recent = self.model.settings.recent
        if 0 < index < len(recent) and self.model.open_object(recent[index]):
            self.frame_object()

    def _open_demo(self) -> None:
        if self.model.open_demo(DEMO_OBJECTS[self.demo.selected_index]):
            self.frame_object()

    def _on_pick_sample(self, text: str, double: bool) -> None:
        index = self.sample_list.selected_index
        if 0 <= index < len(self._order):
            self.model.select(self._order[index])

    def _filter_region(self) -> None:
        holding = self.model.holding_region()
        self.model.message = f"{len(holding)} samples hold the region: {', '.join(map(str, holding)) or 'none'}"
        if holding:
            self.model.select(holding[0])
        self.model.revision += 1

    def _dialog(self, title: str, filters: list[tuple[str, str]], done: Any,
                mode: Any = gui.FileDialog.OPEN) -> None:
        dialog = gui.FileDialog(mode, title, self.window.theme)
        for pattern, text in filters:
            dialog.add_filter(pattern, text)

        def finish(path: str) -> None:
            self.window.close_dialog()
            done(path)
        dialog.set_on_cancel(self.window.close_dialog)
        dialog.set_on_done(finish)
        self.window.show_dialog(dialog)

    def _open_dialog(self) -> None:
        def done(path: str) -> None:
            if self.model.open_object(path):
                self.frame_object()
        self._dialog("Open object", [(MESH_FILTER, "Meshes and USD stages")], done)

    def _open_sequence_dialog(self) -> None:
        self._dialog("Open two-hand sequence", [("*.json *.npz", "Two-hand sequences")], self.model.open_sequence)

    def _export_sequence(self) -> None:
        if self.model.sequence_path is not None:
            self.model.export_sequence(Path(self.model.settings.out) / f"{self.model.sequence_path.stem}.usda")

    # -- input ------------------------------------------------------------------------------
    def _on_mouse(self, event: gui.MouseEvent) -> Any:
        frame = self.view.frame
        x, y = event.x - frame.x, event.y - frame.y
        painting = event.is_modifier_down(gui.KeyModifier.CTRL) and event.is_button_down(gui.MouseButton.LEFT)
        if painting and event.type in (gui.MouseEvent.Type.BUTTON_DOWN, gui.MouseEvent.Type.DRAG):
            self._paint(x, y, stroke=event.type == gui.MouseEvent.Type.DRAG)
            return gui.Widget.EventCallbackResult.CONSUMED
        if event.type == gui.MouseEvent.Type.BUTTON_DOWN:
            self._drag = (x, y)
        elif event.type == gui.MouseEvent.Type.DRAG and self._drag is not None:
            dx, dy = x - self._drag[0], y - self._drag[1]
            self._drag = (x, y)
            if event.is_button_down(gui.MouseButton.RIGHT) or event.is_modifier_down(gui.KeyModifier.SHIFT):
                self.camera.pan(dx, dy, frame.height)
            else:
                self.camera.orbit(dx, dy)
        elif event.type == gui.MouseEvent.Type.BUTTON_UP:
            self._drag = None
            self._shown = (-1, None)       # draw at full size again
        elif event.type == gui.MouseEvent.Type.WHEEL:
            self.camera.zoom(-event.wheel_dy)
        return gui.Widget.EventCallbackResult.CONSUMED

    def _paint(self, x: float, y: float, stroke: bool) -> None:
        """Ctrl+click picks a region point, Ctrl+drag paints more, half a brush apart."""
        frame = self.view.frame
        point = self.pick(self.model, self.camera, x, y, frame.width, frame.height)
        if point is None:
            return
        spacing = 0.5 * self.model.settings.region_radius_cm / 100.0
        if stroke and self.model.region and np.linalg.norm(point - np.asarray(self.model.region[-1])) < spacing:
            return
        self.model.add_region_point(point, stroke=stroke and bool(self.model.region))

    def _on_key(self, event: gui.KeyEvent) -> bool:
        k = gui.KeyName
        if event.key in (k.LEFT_CONTROL, k.RIGHT_CONTROL):
            self._ctrl = event.type == gui.KeyEvent.Type.DOWN
            return False
        if event.type != gui.KeyEvent.Type.DOWN:
            return False
        m = self.model
        moves = {k.LEFT: (-1, 0, 0), k.RIGHT: (1, 0, 0), k.UP: (0, 0, -1), k.DOWN: (0, 0, 1),
                 k.PAGE_UP: (0, 1, 0), k.PAGE_DOWN: (0, -1, 0)}
        actions = {k.N: lambda: m.step(1), k.P: lambda: m.step(-1), k.K: lambda: m.mark("keep"),
                   k.D: lambda: m.mark("discard"), k.R: m.resolve, k.F: self.frame_object, k.HOME: self.reset_view,
                   k.H: lambda: self._set_view("heat_map", not m.view.heat_map),
                   k.W: lambda: self._set_view("wireframe", not m.view.wireframe),
                   k.C: lambda: self._set_view("part_colours", not m.view.part_colours),
                   k.Q: lambda: m.turn((0, 1, 0), -TURN_DEG), k.E: lambda: m.turn((0, 1, 0), TURN_DEG),
                   k.ESCAPE: m.cancel}
        if self._ctrl and event.key in (k.Z, k.Y):
            (m.undo if event.key == k.Z else m.redo)()
        elif event.key in moves:
            m.nudge(np.asarray(moves[event.key]) * NUDGE_M)
        elif event.key in actions:
            actions[event.key]()
        else:
            return False
        return True

    def _on_close(self) -> bool:
        self.model.close()
        return True


SETTLE_S = 0.6    # redraws are dropped now and then: keep ticking this long after a draw


def wait_for_frame(window: AppWindow, timeout_s: float = 10.0) -> bool:
    """Tick the application until the view has been drawn, then for :data:`SETTLE_S` more so
    that the window reaches the screen (tests, scripts); whether it was drawn."""
    app = gui.Application.instance
    drawn = window.frames_drawn
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        app.run_one_tick()
        if window.frames_drawn > drawn:
            settle = time.monotonic() + SETTLE_S
            while time.monotonic() < settle:
                window.window.post_redraw()
                app.run_one_tick()
                time.sleep(0.01)
            return True
        time.sleep(0.005)
    return False


def _number(value: float) -> str:
    return "-" if value != value else f"{value:.2f}"


def run(model: AppModel, open_path: str | None = None) -> None:
    """Start the app: a window over ``model``, ``open_path`` opened, until it closes."""
    gui.Application.instance.initialize()
    window = AppWindow(model)
    if open_path:
        model.open_object(open_path)
        window.frame_object()
    gui.Application.instance.run()
