"""Dock widget: shape signals of a Surface layer (curvature, blebs) as signals on the layer.

Each chosen signal becomes a feature column of the layer (``curvature``, ``gaussian_curvature``,
``blebs``, ``bleb_base``, ``bleb_height``: the names ``usignal3d batch --shape-signals`` uses),
so the surface can be coloured by it and its spectrum computed in "Cellular harmonics" and
compared in "Compare spectra" like any intensity.  With a bleb signal the blebs' necks are
outlined on the surface (a Vectors layer ``<surface> bleb outlines``) and the Results table gets
the cell's bleb count and one row per bleb (area, height, neck perimeter, centre; selecting a
row centres the view on that bleb).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from magicgui.widgets import CheckBox, FloatSpinBox, SpinBox
from napari.layers import Surface, Vectors

from napari_usignal3d._napari import _layers as L
from napari_usignal3d._napari._base import PluginWidget
from napari_usignal3d.shape.blebs import detect_blebs
from napari_usignal3d.shape.curvature import mean_curvature
from napari_usignal3d.shape.signals import SHAPE_SIGNALS, shape_signals

if TYPE_CHECKING:
    import napari

#: the check box label of each shape signal
LABELS = {
    "curvature": "mean curvature",
    "gaussian_curvature": "Gaussian curvature",
    "blebs": "blebs (1 on blebs)",
    "bleb_base": "bleb base band",
    "bleb_height": "bleb height",
}
OUTLINE_SUFFIX = " bleb outlines"


def _lifted(mesh, seg: np.ndarray, by_um: float = 0.03) -> np.ndarray:
    """Outline segments moved a little outward, so the surface does not hide half of them."""
    from scipy.spatial import cKDTree

    from napari_usignal3d.mesh.geometry import vertex_normals

    if not len(seg):
        return seg
    m = mesh.oriented()
    _, near = cKDTree(m.vertices).query(seg.reshape(-1, 3))
    n = vertex_normals(m.vertices, m.faces)[near].reshape(seg.shape)
    return seg + by_um * n


class ShapeSignalsWidget(PluginWidget):
    """Curvature and blebs of a Surface layer as per-vertex signals, outlines and table rows."""

    title = "Shape signals"
    tab_title = "Shape"
    run_text = "Compute"
    run_tip = (
        "Compute the chosen shape signals (curvature, blebs) of 'surface' as new signals; with"
        " blebs, their rows in the Results table."
    )

    def __init__(self, napari_viewer: napari.Viewer) -> None:
        super().__init__(napari_viewer)
        self.surface = self._layer_combo(Surface, "surface")
        self.checks = {
            name: CheckBox(label=LABELS[name], value=name in ("curvature", "blebs"))
            for name in SHAPE_SIGNALS
        }
        self.outline = CheckBox(label="outline blebs", value=True)
        self.form.extend([self.surface, *self.checks.values(), self.outline])
        self.smoothing = FloatSpinBox(
            label="curvature median radius (um)", value=0.0, min=0.0, max=10.0, step=0.05
        )
        self.diffusion = SpinBox(label="curvature diffusion steps", value=0, min=0, max=500)
        self.add_section("Curvature", [self.smoothing, self.diffusion], collapsed=True)
        self.min_radius = FloatSpinBox(
            label="smallest bleb radius (um)", value=0.4, min=0.05, max=20.0, step=0.05
        )
        self.max_radius = FloatSpinBox(
            label="largest bleb radius (um)", value=2.5, min=0.1, max=50.0, step=0.1
        )
        self.height_ratio = FloatSpinBox(
            label="min height / neck radius", value=0.3, min=0.0, max=5.0, step=0.05
        )
        self.base_width = FloatSpinBox(
            label="base band width (um)", value=0.5, min=0.01, max=10.0, step=0.05
        )
        self.add_section(
            "Blebs",
            [self.min_radius, self.max_radius, self.height_ratio, self.base_width],
            collapsed=True,
        )
        self._tips()

    def _tips(self) -> None:
        self.tip(self.surface, "The Surface layer whose shape signals are computed.")
        self.tip(
            self.checks["curvature"],
            "Signed mean curvature (1/um): positive on bulges, negative in necks and dimples.",
        )
        self.tip(self.checks["gaussian_curvature"], "Gaussian curvature (1/um^2).")
        for name in ("blebs", "bleb_base", "bleb_height"):
            self.tip(self.checks[name], "Detects the blebs (u-shape3D's method).")
        self.tip(self.outline, "Draw every bleb's neck on the surface (a Vectors layer).")
        self.tip(self.smoothing, "0: none.", source=mean_curvature, param="smoothing_um")
        self.tip(self.diffusion, "", source=mean_curvature, param="diffusion_steps")
        self.tip(self.min_radius, "", source=detect_blebs, param="min_radius_um")
        self.tip(self.max_radius, "", source=detect_blebs, param="max_radius_um")
        self.tip(self.height_ratio, "", source=detect_blebs, param="min_height_ratio")
        self.tip(self.base_width, "", source=detect_blebs, param="base_width_um")

    def gui_names(self) -> dict[str, str]:
        return {
            "smoothing_um": "'curvature median radius (um)'",
            "diffusion_steps": "'curvature diffusion steps'",
            "min_radius_um": "'smallest bleb radius (um)'",
            "max_radius_um": "'largest bleb radius (um)'",
            "min_height_ratio": "'min height / neck radius'",
            "base_width_um": "'base band width (um)'",
        }

    def options(self) -> tuple[list[str], dict, dict]:
        """The chosen signals, the curvature options and the bleb options."""
        names = [n for n, box in self.checks.items() if box.value]
        if not names:
            raise ValueError("tick at least one shape signal to compute")
        smooth = float(self.smoothing.value)
        curv = {"smoothing_um": smooth or None, "diffusion_steps": int(self.diffusion.value)}
        blebs = {
            "min_radius_um": float(self.min_radius.value),
            "max_radius_um": float(self.max_radius.value),
            "min_height_ratio": float(self.height_ratio.value),
            "base_width_um": float(self.base_width.value),
        }
        return names, curv, blebs

    def run(self) -> None:
        surf = self._require(self.surface.value, "a Surface layer in 'surface'")
        names, curv, bleb_opts = self.options()
        fr = L.layer_frame(surf, L.layer_time(self.viewer, surf), validate="none")

        def work(report):
            report(0, 1, "shape signals")
            return shape_signals(fr.mesh, names, curvature_options=curv, bleb_options=bleb_opts)

        self.task.start(work, lambda out: self._store(surf, fr, *out), desc="shape", total=1)

    def _store(self, surf, fr: L.Frame, signals: dict, blebs) -> str:
        rows = None if fr.t is None and fr.label is None else fr.vertex_slice
        for k, (name, values) in enumerate(signals.items()):
            L.set_signal(surf, name, np.asarray(values, float), rows=rows, show=k == 0)
        text = f"{', '.join(signals)} on {surf.name!r}"
        if blebs is not None:
            self._publish_blebs(surf, fr, blebs)
            text += f": {blebs.n_blebs} blebs"
        return text

    def _publish_blebs(self, surf, fr: L.Frame, blebs) -> None:
        """The outline layer and the Results table rows of a bleb detection."""
        from napari_usignal3d._napari._results_widget import results_changed

        table = blebs.table
        area = float(fr.mesh.area)
        L.set_result_row(
            surf,
            {
                "n_blebs": int(blebs.n_blebs),
                "bleb_area_fraction": float(table["area_um2"].sum()) / area if area else 0.0,
            },
            fr.t,
            fr.label,
        )
        rows = table.rename(columns={f"centre_{a}_um": f"centroid_{a}_um" for a in "zyx"})
        L.set_bleb_rows(surf, rows.to_dict("records"), fr.t, fr.label)
        results_changed(self.viewer)
        if self.outline.value:
            L.state(surf).setdefault("bleb_outline", {})[-1 if fr.t is None else fr.t] = _lifted(
                fr.mesh, blebs.contour
            )
            self._draw_outline(surf)

    def _draw_outline(self, surf) -> None:
        """The necks of every computed time point as one Vectors layer over the surface."""
        segs = L.state(surf).get("bleb_outline", {})
        parts = []
        for t, seg in sorted(segs.items()):
            if not len(seg):
                continue
            start, step = seg[:, 0], seg[:, 1] - seg[:, 0]
            if t >= 0:  # 4D: the time index leads, the segment does not move in time
                start = np.column_stack([np.full(len(seg), float(t)), start])
                step = np.column_stack([np.zeros(len(seg)), step])
            parts.append(np.stack([start, step], axis=1))
        ndim = surf.ndim
        data = np.concatenate(parts) if parts else np.zeros((0, 2, ndim))
        name = surf.name + OUTLINE_SUFFIX
        if name in self.viewer.layers and isinstance(self.viewer.layers[name], Vectors):
            self.viewer.layers[name].data = data
            return
        self.viewer.add_vectors(
            data,
            name=name,
            edge_width=0.08,
            edge_color="magenta",
            vector_style="line",
            length=1.0,
            scale=surf.scale,
            translate=surf.translate,
            blending="translucent",
        )
