"""The viser app: the change-aware model as splats, change instances, cameras, and a small GUI.

GUI (right panel)
-----------------
* Display: colour mode (RGB / change heat-map / RGB with the changed Gaussians highlighted), the
  model (Change-3DGS_inf or 3DGS_ref), the change threshold, and what else to show.
* Clicked camera: click a camera frustum to see its photo | rendered change overlay | change mask.
* Camera path: add the current view as a keyframe, save the keyframes as a path file that
  ``splatkit render RUN --path FILE.json`` renders.
"""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np

from splatkit.cameras import Camera, rotation_to_quaternion
from splatkit.change_instances import change_instances, true_change_boxes
from splatkit.datasets.paslcd import View
from splatkit.viewer.paths import camera_to_keyframe, save_path
from splatkit.viewer.run import ViewerRun, thumbnail
from splatkit.viewer.splats import MODES, TRUE_BOX_RGB, instance_colour, mode_colours, splat_arrays
from splatkit.viewer.video import compose_frame, render_change_view

MODELS = {"change": "Change-3DGS_inf", "reference": "3DGS_ref"}
FRUSTUM_COLOURS = {"reference": (40, 90, 220), "inference": (230, 120, 20)}
#: Frustum size as a fraction of the orbit radius.
FRUSTUM_SCALE = 0.08
#: The browser starts behind the first inference camera, this many times its distance from the centre
#: (at the camera itself the view would be its frustum's photo) ...
START_PULL_BACK = 1.2
#: ... and this fraction of the orbit radius higher, looking over the frusta onto the scene.
START_RAISE = 0.6


def _wxyz(camera_to_world: np.ndarray) -> tuple[float, float, float, float]:
    w, x, y, z = rotation_to_quaternion(camera_to_world)
    return float(w), float(x), float(y), float(z)


def _fov_y(camera: Camera) -> float:
    """Vertical field of view in radians."""
    return float(2 * np.arctan(0.5 * camera.height / camera.fy))


class ChangeViewer:
    """A running viewer of one run (the server runs in its own threads; this object controls it).

    Parameters
    ----------
    run : ViewerRun
    host : str
        Interface to bind; 127.0.0.1 keeps the viewer private to this machine.
    port : int
        Port to listen on (viser takes the next free one when it is busy; see :attr:`port`).
    cmap : str
        Colour map of the heat-map and the change overlays.
    """

    def __init__(self, run: ViewerRun, *, host: str = "127.0.0.1", port: int = 8080, cmap: str = "inferno"):
        import viser

        self.run, self.cmap = run, cmap
        self.mode, self.model, self.threshold = "rgb", "change", 0.5
        self.keyframes: list[dict] = []
        self.last_view: tuple[View, np.ndarray] | None = None
        self._lock = threading.Lock()
        self._base = splat_arrays(run.change_model)
        self.server = viser.ViserServer(host=host, port=port, verbose=False, label="splatkit change viewer")
        self._add_scene()
        self._add_gui()

    # ------------------------------------------------------------------ properties
    @property
    def port(self) -> int:
        return self.server.get_port()

    @property
    def url(self) -> str:
        return f"http://{self.server.get_host()}:{self.port}"

    # ------------------------------------------------------------------ scene
    def _add_scene(self) -> None:
        scene, frame = self.server.scene, self.run.frame
        scene.set_up_direction(np.asarray(frame.up, np.float64))
        start = self.run.template
        eye = frame.center + START_PULL_BACK * (start.center - frame.center) + START_RAISE * frame.radius * frame.up
        self.server.initial_camera.position = np.asarray(eye, np.float64)
        self.server.initial_camera.look_at = np.asarray(frame.center, np.float64)
        self.server.initial_camera.up = np.asarray(frame.up, np.float64)
        self.server.initial_camera.fov = _fov_y(start)
        b = self._base
        self.change_splats = scene.add_gaussian_splats("/models/change", b.centers, b.covariances, b.rgbs,
                                                       b.opacities)
        self.reference_splats = None
        if self.run.reference_model is not None:
            r = splat_arrays(self.run.reference_model)
            self.reference_splats = scene.add_gaussian_splats("/models/reference", r.centers, r.covariances,
                                                              r.rgbs, r.opacities, visible=False)
        self._instance_nodes: list = []
        self._add_instances()
        self._true_nodes = self._add_true_boxes()
        self._camera_nodes = [self._add_frustum(view, kind) for kind, views in
                              (("reference", self.run.reference_views), ("inference", self.run.inference_views))
                              for view in views]

    def _add_box(self, group: str, index: int, center, rotation, extent, colour, text: str) -> list:
        scene = self.server.scene
        box = scene.add_box(f"/{group}/{index}", color=colour, dimensions=np.asarray(extent, np.float64),
                            wireframe=True, wxyz=_wxyz(np.asarray(rotation)), position=np.asarray(center, np.float64))
        top = np.asarray(center, np.float64) + 0.5 * float(np.max(extent)) * self.run.frame.up
        label = scene.add_label(f"/{group}_labels/{index}", text, position=top)
        return [box, label]

    def _add_instances(self) -> None:
        for node in self._instance_nodes:
            node.remove()
        self.instances = change_instances(self.run.change_model, threshold=self.threshold)
        self._instance_nodes = []
        for inst in self.instances:
            text = f"change {inst.id}: mean c̃ {inst.mean_change:.2f}, volume {inst.volume:.3g}"
            self._instance_nodes += self._add_box("instances", inst.id, inst.obb_center, inst.obb_rotation,
                                                  inst.obb_extent, instance_colour(inst.id), text)

    def _add_true_boxes(self) -> list:
        if self.run.true_boxes_path is None:
            return []
        nodes = []
        for i, box in enumerate(true_change_boxes(self.run.true_boxes_path)):
            text = f"true {box['type']}: {box['object']} ({box['state']})"
            nodes += self._add_box("true_boxes", i, box["center"], box["rotation"], box["extent"], TRUE_BOX_RGB,
                                   text)
        return nodes

    def _add_frustum(self, view: View, kind: str):
        cam = view.camera
        handle = self.server.scene.add_camera_frustum(
            f"/cameras/{kind}/{Path(cam.name).stem}", fov=_fov_y(cam), aspect=cam.width / cam.height,
            scale=FRUSTUM_SCALE * self.run.frame.radius, thickness=1.5, thickness_units="screen",
            color=FRUSTUM_COLOURS[kind], image=thumbnail(view.image()), wxyz=_wxyz(cam.R.T), position=cam.center)

        def clicked(_event) -> None:
            self.show_camera(view)

        handle.on_click(clicked)
        return handle

    # ------------------------------------------------------------------ GUI
    def _add_gui(self) -> None:
        gui = self.server.gui
        with gui.add_folder("Display"):
            self.mode_input = gui.add_dropdown("Colour", tuple(MODES.values()), initial_value=MODES[self.mode])
            models = tuple(MODELS.values()) if self.reference_splats is not None else (MODELS["change"],)
            self.model_input = gui.add_dropdown("Model", models, initial_value=MODELS["change"])
            self.threshold_input = gui.add_slider("Change threshold", min=0.0, max=1.0, step=0.01,
                                                  initial_value=self.threshold)
            self.show_instances = gui.add_checkbox("Change instances", initial_value=True)
            self.show_true = gui.add_checkbox("True boxes", initial_value=True, visible=bool(self._true_nodes))
            self.show_cameras = gui.add_checkbox("Cameras", initial_value=True)
        with gui.add_folder("Clicked camera"):
            self.camera_text = gui.add_markdown("Click a camera to see photo | change overlay | change mask.")
            self.camera_image = gui.add_image(np.full((8, 24, 3), 255, np.uint8), label="photo | change | mask")
        with gui.add_folder("Camera path"):
            self.path_file = gui.add_text("File", initial_value=str(self.run.root / "camera_path.json"))
            add_button = gui.add_button("Add current view as keyframe")
            save_button = gui.add_button("Save camera path")
            clear_button = gui.add_button("Clear keyframes")
            self.path_text = gui.add_markdown("0 keyframes")
        self.mode_input.on_update(lambda _: self.set_mode(_key(MODES, self.mode_input.value)))
        self.model_input.on_update(lambda _: self.set_model(_key(MODELS, self.model_input.value)))
        self.threshold_input.on_update(lambda _: self.set_threshold(float(self.threshold_input.value)))
        self.show_instances.on_update(lambda _: _set_visible(self._instance_nodes, self.show_instances.value))
        self.show_true.on_update(lambda _: _set_visible(self._true_nodes, self.show_true.value))
        self.show_cameras.on_update(lambda _: _set_visible(self._camera_nodes, self.show_cameras.value))
        add_button.on_click(lambda event: self._add_client_keyframe(event.client))
        save_button.on_click(lambda event: self._save_from_gui(event.client))
        clear_button.on_click(lambda _: self._set_keyframes([]))

    # ------------------------------------------------------------------ actions
    def set_mode(self, mode: str) -> None:
        """Colour the change model by ``mode`` (a key of :data:`~splatkit.viewer.splats.MODES`)."""
        rgbs, opacities = mode_colours(self.run.change_model, mode, self.threshold, self.cmap)
        with self._lock:
            self.mode = mode
            self.change_splats.set_gaussians(self._base.centers, self._base.covariances, rgbs, opacities)
        if self.mode_input.value != MODES[mode]:
            # viser's value setter is declared in a way mypy cannot see (an asymmetric property)
            self.mode_input.value = MODES[mode]  # type: ignore[misc]

    def set_model(self, model: str) -> None:
        """Show Change-3DGS_inf (``"change"``) or 3DGS_ref (``"reference"``)."""
        if model not in MODELS or (model == "reference" and self.reference_splats is None):
            raise ValueError(f"model {model!r} is not available; choose one of "
                             f"{['change'] + (['reference'] if self.reference_splats is not None else [])}")
        self.model = model
        self.change_splats.visible = model == "change"
        if self.reference_splats is not None:
            self.reference_splats.visible = model == "reference"

    def set_threshold(self, threshold: float) -> None:
        """Re-threshold the changed Gaussians: the colours of the current mode and the change instances."""
        self.threshold = float(threshold)
        self.set_mode(self.mode)
        with self._lock:
            self._add_instances()
            _set_visible(self._instance_nodes, self.show_instances.value)

    def show_camera(self, view: View) -> np.ndarray:
        """Render the change mask at a captured camera; show photo | overlay | mask in the GUI.

        Returns
        -------
        (H, 3 W + gaps, 3) uint8
            The image shown: the photo, then the change overlay and the mask of the rendered model.
        """
        with self._lock:
            rendered = render_change_view(self.run.change_model, view.camera, self.run.reference_model)
        rendered.rgb = view.image()  # the photo, with the rendered change over it
        image = compose_frame(rendered, self.cmap)
        self.camera_image.image = image
        share = float(rendered.binary.mean())
        self.camera_text.content = f"**{view.name}**: {share:.1%} of the pixels changed"
        self.last_view = (view, image)
        return image

    def show_overlays(self, *, instances: bool | None = None, true_boxes: bool | None = None,
                      cameras: bool | None = None) -> None:
        """Show or hide the instance boxes, the true boxes and the camera frusta (None leaves one as it is)."""
        for checkbox, value in ((self.show_instances, instances), (self.show_true, true_boxes),
                                (self.show_cameras, cameras)):
            if value is not None:
                checkbox.value = bool(value)  # type: ignore[misc]  # viser's setter, invisible to mypy
        _set_visible(self._instance_nodes, self.show_instances.value)
        _set_visible(self._true_nodes, self.show_true.value)
        _set_visible(self._camera_nodes, self.show_cameras.value)

    def add_keyframe(self, position, wxyz, fov_y: float) -> int:
        """Append a keyframe (camera centre, camera-to-world ``wxyz`` in OpenCV axes, vertical fov in radians)."""
        self.keyframes.append({"position": [float(v) for v in position], "wxyz": [float(v) for v in wxyz],
                               "fov_y_deg": float(np.rad2deg(fov_y))})
        self._set_keyframes(self.keyframes)
        return len(self.keyframes)

    def save_camera_path(self, path: str | Path) -> Path:
        """Write the keyframes as a path file (the run's image size); returns the path."""
        if not self.keyframes:
            self.keyframes = [camera_to_keyframe(self.run.template)]
        template = self.run.template
        return save_path(self.keyframes, path, width=template.width, height=template.height)

    def _add_client_keyframe(self, client) -> None:
        if client is not None:
            self.add_keyframe(client.camera.position, client.camera.wxyz, client.camera.fov)

    def _save_from_gui(self, client) -> None:
        if not self.keyframes:
            self._add_client_keyframe(client)
        path = self.save_camera_path(self.path_file.value)
        self.path_text.content = f"{len(self.keyframes)} keyframes saved to `{path}`"

    def _set_keyframes(self, keyframes: list[dict]) -> None:
        self.keyframes = list(keyframes)
        self.path_text.content = f"{len(self.keyframes)} keyframes"

    def stop(self) -> None:
        """Stop the server (frees the port)."""
        self.server.stop()


def _key(table: dict[str, str], label: str) -> str:
    return next(k for k, v in table.items() if v == label)


def _set_visible(nodes: list, visible: bool) -> None:
    for node in nodes:
        node.visible = bool(visible)
