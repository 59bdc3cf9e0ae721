# leafpipe default shot: a small garden, three trees shedding 100k leaves in low autumn sun.
# Preview settings (what `make render` renders); production settings are in the README.
version: 1
name: garden
seed: 20151020
frames: {start: 1001, end: 1072, fps: 24}
leaves:
  count: 100000
  species:
    - {name: maple, weight: 0.5, size_m: [0.10, 0.10], colours: ["#c4471b", "#e0921f", "#9c2a14", "#d8b02a"]}
    - {name: oak, weight: 0.3, size_m: [0.07, 0.11], colours: ["#8a5a22", "#a8742c", "#6e4a1c"]}
    - {name: birch, weight: 0.2, size_m: [0.05, 0.07], colours: ["#e6c23a", "#d9a826", "#b9a032"]}
  wind_susceptibility: {min: 0.5, max: 1.1}
emitters:
  - {name: maple_tree, center: [-3.2, 4.6, -2.0], radii: [2.2, 1.6, 2.2], weight: 0.45,
     release: {start_s: 0.0, end_s: 3.0, profile: ramp_up}}
  - {name: oak_tree, center: [3.4, 5.0, -3.5], radii: [2.6, 1.8, 2.4], weight: 0.35,
     release: {start_s: 0.0, end_s: 3.0}}
  - {name: birch_tree, center: [0.6, 4.0, -6.5], radii: [1.6, 1.8, 1.6], weight: 0.20,
     release: {start_s: 0.5, end_s: 3.0}}
wind: {strength: 0.6, base_speed_mps: 0.3, direction: [1.0, 0.0, 0.3]}
ground: {height: 0.0, size_m: 400.0, colour: "#4b5a2c"}
camera: {position: [0.0, 1.7, 9.5], target: [0.0, 2.6, -2.5], focal_length_mm: 30.0}
lighting: {type: sunsky, sun_elevation_deg: 26.0, sun_azimuth_deg: 70.0, turbidity: 3.0}
render:
  resolution: [480, 270]
  spp: 8
  max_depth: 5
  aov_spp: 4
  motion_blur: {shutter_deg: 180, samples: 3}
outputs:
  exr: {path: "renders/{shot}/{shot}.####.exr"}
  usd: {dir: "cache/{shot}"}
  preview: {exposure_ev: 1.5, view: aces}
