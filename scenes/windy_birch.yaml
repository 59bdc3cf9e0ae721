# A single birch in a strong gusty wind, 23.976 fps, ACEScg EXRs with DWAA beauty.
version: 2
name: windy_birch
seed: 7
frames: {start: 1, end: 48, fps: "24000/1001"}
leaves:
  count: 20000
  species:
    - {name: birch, size_m: [0.05, 0.07], mass_per_area_gsm: 75, colours: ["#e6c23a", [0.85, 0.62, 0.15]]}
  wind_susceptibility: {min: 0.9, max: 1.4}
features:
  duration_concentration: 2.0
emitters:
  - {name: birch, center: [0.0, 5.0, 0.0], radii: [1.5, 2.0, 1.5], release: {start_s: 0.0, end_s: 1.5, profile: ramp_down}}
wind:
  strength: 2.0
  direction: [0.0, 0.0, -1.0]
  gust: {amplitude: 1.5, frequency_hz: 0.4, wavelength_m: 6.0}
ground: {height: -0.5, colour: [0.25, 0.3, 0.15]}
camera:
  keyframes:
    - {frame: 1, position: [6.0, 2.0, 6.0], target: [0.0, 3.0, 0.0]}
    - {frame: 48, position: [7.0, 1.5, 2.0], target: [0.0, 2.0, -2.0]}
  f_stop: 4.0
  focus_distance_m: 8.0
lighting: {type: sunsky, sun_elevation_deg: 35.0, sun_azimuth_deg: 120.0}
render: {resolution: [320, 180], spp: 8, motion_blur: {shutter_deg: 270, samples: 3}}
outputs:
  exr: {path: "renders/{shot}/{shot}.####.exr", compression: dwaa, colour_space: acescg}
