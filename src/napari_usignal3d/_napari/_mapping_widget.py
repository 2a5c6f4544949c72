"""Dock widget: transfer a signal from one cell surface to another (orbifold Tutte embedding)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from napari.layers import Surface

from napari_usignal3d._napari import _layers as L
from napari_usignal3d._napari._base import PluginWidget
from napari_usignal3d.mapping.orbifold import map_signal

if TYPE_CHECKING:
    import napari


class MapSignalWidget(PluginWidget):
    """Transfer a signal from one cell surface to another (orbifold Tutte embedding)."""

    title = "Map signal to another cell"
    tab_title = "Map"
    run_text = "Map"
    run_tip = (
        "Carry 'source signal' from 'source surface' onto 'target surface' (orbifold Tutte"
        " map of the two genus-0 surfaces) as a new signal there."
    )

    def __init__(self, napari_viewer: napari.Viewer) -> None:
        super().__init__(napari_viewer)
        self.source = self._layer_combo(Surface, "source surface")
        self.signal = self._signal_combo(self.source, "source signal")
        self.target = self._layer_combo(Surface, "target surface")
        self.form.extend([self.source, self.signal, self.target])
        self.tip(
            self.source,
            "Closed genus-0 surface that holds the signal.",
            source=map_signal,
            param="source_mesh",
        )
        self.tip(
            self.signal,
            "The signal to transfer (it follows the one the source shows until you pick one).",
            source=map_signal,
            param="source_values",
        )
        self.tip(
            self.target,
            "The surface that receives the signal (a new signal there).",
            source=map_signal,
            param="target_mesh",
        )

    def run(self) -> None:
        src = self._require(self.source.value, "a Surface layer in 'source surface'")
        tgt = self._require(self.target.value, "a Surface layer in 'target surface'")
        if src is tgt:
            raise ValueError("source and target are the same layer; pick another target")
        fs = L.layer_frame(src, L.layer_time(self.viewer, src), validate="none")
        ft = L.layer_frame(tgt, L.layer_time(self.viewer, tgt), validate="none")
        sig = self._signal_name(self.signal.value)
        u = L.get_signal(src, sig)[fs.vertex_slice]
        name = f"{sig or L.state(src).get('signal') or 'values'} from {src.name}"

        def work(report):
            report(0, 1)
            return map_signal(fs.mesh, u, ft.mesh)

        def done(res):
            values = res
            rows = None if ft.t is None and ft.label is None else ft.vertex_slice
            L.set_signal(tgt, name, np.asarray(values, float), rows=rows)
            return f"signal {name!r} mapped onto {tgt.name!r}"

        self.task.start(work, done, desc="mapping", total=1)
