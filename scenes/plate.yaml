# leafpipe plate shot: CG leaves to composite over a live-action plate. The camera is the plate's
# matchmove (a USD camera with roll, a zoom from 30 to 40 mm and a film-back offset); the paved
# ground and the crate that stand in the plate are holdouts: they hide the leaves behind them and
# catch the leaves' shadows (the EXR's shadow layer), but render black with alpha 0; the sky lights
# the leaves and is hidden from the camera. Assets and the synthetic plate from
# `python tools/make_plate_assets.py`; the comp: `leafpipe comp` (README, "Leaves over a plate").
version: 2
name: plate
seed: 20261225
frames: {start: 1001, end: 1024, fps: 24}
leaves:
  count: 4000
  species:
    - {name: maple, weight: 0.6, size_m: [0.09, 0.12], colours: ["#c4471b", "#e0921f", "#9c2a14", "#d8b02a"]}
    - {name: oak, weight: 0.4, size_m: [0.07, 0.10], colours: ["#8a5a22", "#a8742c", "#6e4a1c"]}
  wind_susceptibility: {min: 0.4, max: 0.9}
emitters:
  # out of frame above the crate: leaves that fell earlier lie on the paving and the crate, some still fall
  - {name: overhead, center: [0.0, 5.0, -0.5], radii: [3.5, 0.5, 2.5], trunk: false,
     release: {start_s: -8.0, end_s: 1.0}}
wind: {strength: 0.3, base_speed_mps: 0.4, direction: [1.0, 0.0, 0.3]}
ground: {height: 0.0, size_m: 60.0, colour: "#8f877a", holdout: true}
set:
  - {name: crate, file: assets/plate_crate.obj, colour: "#8a5a33", holdout: true}
camera:
  usd: {file: assets/plate_camera.usda, prim: /Matchmove/Rig/Camera}
lighting: {type: sunsky, sun_elevation_deg: 38.0, sun_azimuth_deg: 120.0, turbidity: 3.0, background: hidden}
simulation: {preroll_s: 8.0}
render:
  resolution: [480, 270]
  spp: 8
  max_depth: 4
  motion_blur: {shutter_deg: 180, samples: 3}
outputs:
  exr: {path: "renders/{shot}/{shot}.####.exr"}
  usd: {dir: "cache/{shot}"}
  preview: {exposure_ev: 1.5, view: standard}
