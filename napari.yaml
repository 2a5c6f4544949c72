name: napari-usignal3d
display_name: napari-usignal3d
visibility: public
categories: ["Measurement", "Visualization"]
contributions:
  commands:
    # --- widgets ---------------------------------------------------------------------------
    - id: napari-usignal3d.make_surface_widget
      title: Cell surface from image
      python_name: napari_usignal3d._napari._surface_widget:SurfaceFromImageWidget
    - id: napari-usignal3d.make_intensity_widget
      title: Measure intensity
      python_name: napari_usignal3d._napari._intensity_widget:MeasureIntensityWidget
    - id: napari-usignal3d.make_harmonics_widget
      title: Cellular harmonics
      python_name: napari_usignal3d._napari._harmonics_widget:HarmonicsWidget
    - id: napari-usignal3d.make_reconstruct_widget
      title: Reconstruct / filter
      python_name: napari_usignal3d._napari._reconstruct_widget:ReconstructWidget
    - id: napari-usignal3d.make_compare_widget
      title: Compare spectra
      python_name: napari_usignal3d._napari._compare_widget:CompareSpectraWidget
    - id: napari-usignal3d.make_pattern_widget
      title: Synthetic pattern
      python_name: napari_usignal3d._napari._pattern_widget:SyntheticPatternWidget
    - id: napari-usignal3d.make_mapping_widget
      title: Map signal to another cell
      python_name: napari_usignal3d._napari._mapping_widget:MapSignalWidget
    - id: napari-usignal3d.make_results_widget
      title: Results table
      python_name: napari_usignal3d._napari._results_widget:ResultsTableWidget
    - id: napari-usignal3d.make_stats_widget
      title: Conditions and statistics
      python_name: napari_usignal3d._napari._stats_widget:StatisticsWidget
    - id: napari-usignal3d.make_shape_widget
      title: Shape signals
      python_name: napari_usignal3d._napari._shape_widget:ShapeSignalsWidget
    # --- readers -----------------------------------------------------------------------------
    - id: napari-usignal3d.get_mesh_reader
      title: Open a mesh with per-vertex values
      python_name: napari_usignal3d._napari._reader:get_mesh_reader
    - id: napari-usignal3d.get_spectrum_reader
      title: Open a spectrum table (CSV)
      python_name: napari_usignal3d._napari._reader:get_spectrum_reader
    # --- menu commands -----------------------------------------------------------------------
    - id: napari-usignal3d.open_mesh_zyx
      title: Open a mesh with napari (z, y, x) columns...
      python_name: napari_usignal3d._napari._open_zyx:open_mesh_zyx
    - id: napari-usignal3d.open_analysis
      title: Open a cellular-harmonics analysis folder...
      python_name: napari_usignal3d._napari._session:open_analysis_menu
    # --- writers -----------------------------------------------------------------------------
    - id: napari-usignal3d.write_surface
      title: Save a surface with its per-vertex signals
      python_name: napari_usignal3d._napari._writer:write_surface
    - id: napari-usignal3d.write_spectrum_csv
      title: Save the spectra of a surface as CSV
      python_name: napari_usignal3d._napari._writer:write_spectrum_csv
    # --- sample data -------------------------------------------------------------------------
    - id: napari-usignal3d.sample_blebby_image
      title: Blebby cell image (membrane + reporter)
      python_name: napari_usignal3d._napari._sample_data:blebby_cell_image
    - id: napari-usignal3d.sample_blebby_mesh
      title: Blebby cell surface
      python_name: napari_usignal3d._napari._sample_data:blebby_cell_mesh
    - id: napari-usignal3d.sample_sphere_dots
      title: Sphere with polka dots
      python_name: napari_usignal3d._napari._sample_data:sphere_polka_dots
    - id: napari-usignal3d.sample_ellipsoid_dots
      title: Ellipsoid with polka dots
      python_name: napari_usignal3d._napari._sample_data:ellipsoid_polka_dots
  widgets:
    - command: napari-usignal3d.make_surface_widget
      display_name: Cell surface from image
    - command: napari-usignal3d.make_intensity_widget
      display_name: Measure intensity
    - command: napari-usignal3d.make_harmonics_widget
      display_name: Cellular harmonics
    - command: napari-usignal3d.make_reconstruct_widget
      display_name: Reconstruct / filter
    - command: napari-usignal3d.make_compare_widget
      display_name: Compare spectra
    - command: napari-usignal3d.make_pattern_widget
      display_name: Synthetic pattern
    - command: napari-usignal3d.make_mapping_widget
      display_name: Map signal to another cell
    - command: napari-usignal3d.make_results_widget
      display_name: Results table
    - command: napari-usignal3d.make_stats_widget
      display_name: Conditions and statistics
    - command: napari-usignal3d.make_shape_widget
      display_name: Shape signals
  readers:
    - command: napari-usignal3d.get_mesh_reader
      filename_patterns: ["*.ply", "*.obj", "*.off", "*.stl", "*.vtk", "*.vtu", "*.dae", "*.mat"]
      accepts_directories: false
    - command: napari-usignal3d.get_spectrum_reader
      filename_patterns: ["*.csv"]
      accepts_directories: false
  menus:
    napari/file/io_utilities:
      - command: napari-usignal3d.open_mesh_zyx
      - command: napari-usignal3d.open_analysis
  writers:
    - command: napari-usignal3d.write_surface
      layer_types: ["surface"]
      filename_extensions: [".ply", ".vtk", ".vtu"]
      display_name: surface with per-vertex signals
    - command: napari-usignal3d.write_spectrum_csv
      layer_types: ["surface"]
      filename_extensions: [".csv"]
      display_name: spectrum table
  sample_data:
    - command: napari-usignal3d.sample_blebby_image
      key: blebby_cell_image
      display_name: Blebby cell image (membrane + reporter)
    - command: napari-usignal3d.sample_blebby_mesh
      key: blebby_cell_mesh
      display_name: Blebby cell surface with reporter signal
    - command: napari-usignal3d.sample_sphere_dots
      key: sphere_polka_dots
      display_name: Sphere with 16 polka dots
    - command: napari-usignal3d.sample_ellipsoid_dots
      key: ellipsoid_polka_dots
      display_name: Ellipsoid with 16 polka dots
