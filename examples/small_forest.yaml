# A small forest for the examples: a 60 m world, 40 trees per hectare, no specimens, seed 11 (whose
# take-off area and the few metres west of it are clear). The `world:` section is sim.world_config.WorldConfig
# (ENU metres, origin = home on the ground); the camera renders 320 x 240, the flight camera's size.
seed: 11

world:
  terrain:
    size_m: 60.0
    cell_m: 1.0
    relief_amplitude_m: 1.5
    relief_wavelength_m: 40.0
    texture_px: 1024
  survey_area: {xmin_m: -20.0, xmax_m: 20.0, ymin_m: -20.0, ymax_m: 20.0}
  trees:
    density_per_ha: 40.0
    trunk_radius_m: [0.15, 0.35]
    trunk_height_m: [3.0, 6.0]
    canopy_radius_m: [1.5, 3.0]
    clear_radius_m: 4.0
  rocks:
    count: 4
    size_m: [0.4, 1.4]
  bushes:
    count: 4
    size_m: [0.5, 1.3]
  specimens:
    count: 0
  home: {lat_deg: 46.5, lon_deg: 7.9, alt_m: 1200.0}

camera: {width_px: 320, height_px: 240}
