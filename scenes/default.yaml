# leafpipe default shot: a garden in late autumn, low sun behind the trees. Three trees from
# `leafpipe asset tree` (scenes/assets) shed part of their leaves; a tree overhanging the camera,
# out of frame, sends a flurry across it, and a few of its leaves fall just in front of the lens
# (large and out of focus at f/2); two gusts push the flurry along; 20 s of pre-roll lay a carpet of
# earlier leaves on the lawn before the first frame; past the lawn a hazy tree line. Preview settings (what `make render` renders); production settings
# are in the README.
version: 2
name: garden
seed: 20151020
frames: {start: 1001, end: 1072, fps: 24}
leaves:
  count: 85000
  species:
    - {name: maple, weight: 0.5, size_m: [0.10, 0.10], mass_per_area_gsm: 65, colours: ["#c4471b", "#e0921f", "#9c2a14", "#d8b02a"]}
    - {name: oak, weight: 0.3, size_m: [0.07, 0.11], mass_per_area_gsm: 90, colours: ["#8a5a22", "#a8742c", "#6e4a1c"]}
    - {name: birch, weight: 0.2, size_m: [0.05, 0.07], mass_per_area_gsm: 75, colours: ["#e6c23a", "#d9a826", "#b9a032"]}
  wind_susceptibility: {min: 0.5, max: 1.1}
emitters:
  # the trees: every leaf card of the asset is a leaf; 30 % of them fall between 20 s before the
  # first frame and 3 s into the shot, the rest stay on the tree and sway
  - {name: maple_tree, from_mesh: {file: assets/maple.ply, translate: [-4.0, 0.0, -1.5], colour: "#5a4636"},
     species: [maple], release: {start_s: -20.0, end_s: 3.0, fraction: 0.25}}
  - {name: oak_tree, from_mesh: {file: assets/oak.ply, translate: [2.6, 0.0, -3.5], colour: "#4f4538"},
     species: [oak], release: {start_s: -20.0, end_s: 3.0, fraction: 0.25}}
  - {name: birch_tree, from_mesh: {file: assets/birch.ply, translate: [-1.0, 0.0, -7.5], colour: "#b3aa98"},
     species: [birch], release: {start_s: -20.0, end_s: 3.0, fraction: 0.25}}
  # out of frame, above the camera: the flurry that crosses the frame in the wind
  - {name: overhang, center: [-3.0, 7.2, 0.5], radii: [5.0, 0.8, 2.5], trunk: false, weight: 0.25,
     release: {start_s: -10.0, end_s: 3.0}}
  # the same tree's leaves that fall through the first metres in front of the lens
  - {name: near_lens, center: [0.4, 2.9, 8.2], radii: [1.6, 0.5, 0.5], trunk: false, weight: 0.006,
     species: [maple], release: {start_s: -1.5, end_s: 2.5}}
  # leaves shed before the shot: all of them lie on the lawn by the first frame
  - {name: carpet, center: [0.0, 1.5, -5.0], radii: [13.0, 1.0, 10.0], trunk: false, weight: 0.75,
     release: {start_s: -20.0, end_s: -12.0}}
# two gusts (keys: speed and strength multipliers) move the flurry along in clusters
wind: {strength: 0.6, base_speed_mps: 0.6, direction: [1.0, 0.0, 0.3],
       keys: [{time_s: 0.0, speed: 1.0}, {time_s: 0.6, speed: 2.2, strength: 1.4}, {time_s: 1.4, speed: 1.0},
              {time_s: 2.0, speed: 1.0}, {time_s: 2.5, speed: 1.9, strength: 1.3}, {time_s: 3.0, speed: 1.0}]}
ground: {height: 0.0, size_m: 400.0, colour: "#4b5a2c", texture: lawn}
# EV100 12.5: a low sun, backlit (sunny 16 would be 15); f/2 at 30 mm focused on the maple: the
# leaves in the first metres are discs of blur
camera: {position: [0.0, 1.7, 9.5], target: [0.0, 1.9, -2.5], focal_length_mm: 30.0, f_stop: 2.0,
         focus_distance_m: 11.5, ev100: 12.5}
lighting: {type: sunsky, sun_elevation_deg: 22.0, sun_azimuth_deg: 225.0, turbidity: 3.0}
world: {backdrop: {distance_m: 130.0, height_m: 11.0}, haze_distance_m: 700.0}
simulation: {preroll_s: 20.0}
render:
  resolution: [480, 270]
  spp: 8
  max_depth: 5
  motion_blur: {shutter_deg: 180, samples: 3}
outputs:
  exr: {path: "renders/{shot}/{shot}.####.exr"}
  usd: {dir: "cache/{shot}"}
  preview: {exposure_ev: 0.0, view: aces}
