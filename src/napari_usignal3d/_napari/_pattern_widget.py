"""Dock widget: paint a synthetic polka-dot pattern on a Surface layer as a new signal."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from magicgui.widgets import ComboBox, FloatSpinBox, SpinBox
from napari.layers import Surface

from napari_usignal3d._napari import _layers as L
from napari_usignal3d._napari._base import PluginWidget
from napari_usignal3d.synthetic.patterns import polka_dots

if TYPE_CHECKING:
    import napari


class SyntheticPatternWidget(PluginWidget):
    """Paint polka dots (:func:`napari_usignal3d.polka_dots`) on a Surface layer as a new signal."""

    title = "Synthetic pattern"
    tab_title = "Pattern"
    run_text = "Paint"
    run_tip = "Paint the polka dots on 'surface' (each object of a layer of many) as a new signal."

    def __init__(self, napari_viewer: napari.Viewer) -> None:
        super().__init__(napari_viewer)
        self.surface = self._layer_combo(Surface, "surface")
        self.n_dots = SpinBox(label="number of dots", value=16, min=1, max=100_000)
        self.area_fraction = FloatSpinBox(
            label="dotted area fraction", value=0.3, min=0.01, max=0.99, step=0.05
        )
        self.edge = ComboBox(label="edge", choices=["step", "smooth"])
        self.placement = ComboBox(label="placement", choices=["uniform", "random", "patchy"])
        self.distance = ComboBox(label="distance", choices=["geodesic", "euclidean"])
        self.seed = SpinBox(label="seed", value=0, min=0, max=2**31 - 1)
        self.form.extend([self.surface, self.n_dots, self.area_fraction, self.edge])
        self.add_section("Options", [self.placement, self.distance, self.seed], collapsed=True)
        self.tip(self.surface, "The Surface layer that receives the pattern as a new signal.")
        self.tip(self.n_dots, "Number of equal dots (their centres spread over the surface).")
        self.tip(
            self.area_fraction,
            "Fraction of the surface area the dots cover (0..1).",
            source=polka_dots,
            param="area_fraction",
        )
        self.tip(self.edge, "", source=polka_dots, param="edge")
        self.tip(
            self.placement,
            "uniform: centres spread evenly over the surface; random: centres at random;"
            " patchy: centres gathered on one side.",
        )
        self.tip(self.distance, "", source=polka_dots, param="distance")
        self.tip(
            self.seed, "Seed of the random placement (integer).", source=polka_dots, param="seed"
        )

    def run(self) -> None:
        surf = self._require(self.surface.value, "a Surface layer in 'surface'")
        frames = L.layer_frames(
            surf, L.layer_time(self.viewer, surf), label="all" if L.is_multi(surf) else None
        )
        kw = {
            "n_dots": int(self.n_dots.value),
            "area_fraction": float(self.area_fraction.value),
            "edge": self.edge.value,
            "placement": self.placement.value,
            "distance": self.distance.value,
            "seed": int(self.seed.value),
        }
        name = f"dots{kw['n_dots']}_{kw['placement']}_{kw['edge']}"

        def work(report):
            out = []
            for j, fr in enumerate(frames):
                report(j, len(frames))
                out.append((fr, polka_dots(fr.mesh, **kw)))
            return out

        def done(out):
            for fr, values in out:
                whole = fr.t is None and fr.label is None
                rows = None if whole else fr.vertex_slice
                L.set_signal(surf, name, np.asarray(values, float), rows=rows)
            return f"signal {name!r} painted on {surf.name!r}"

        self.task.start(work, done, desc="polka dots", total=len(frames))
