"""Whole workflows on top of the core, all running one object through :mod:`.pipeline` (the
single-object pipeline): one image (:mod:`.image_analysis`), every labelled object of one image
(:mod:`.label_analysis`), batches of many cells (:mod:`.batches`, the driver, with
:mod:`.batch_tasks`, :mod:`.batch_cells`, :mod:`.batch_tables`, :mod:`.label_batches`, the cell
folders, time-limited cell processes and failure descriptions), the validation suite and the
demo.  Processes come from :mod:`napari_usignal3d.processes` and
:mod:`napari_usignal3d.child_process`."""
