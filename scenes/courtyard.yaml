# leafpipe courtyard shot: leaves in a set they collide with. A maple over a courtyard with a bench,
# a car-like prop, four steps onto a landing and a shed with a 40 deg pitched roof (OBJ props from
# tools/make_courtyard_assets.py); the ground is a height field with a sunken bed in front of the
# bench (45 degree banks: leaves slide off them and gather on its floor). 12 s of pre-roll lay the leaves that fell earlier on the props and the ground: they
# rest on the bench seat, the car's bonnet and roof, the treads and the landing, and slide off the
# windscreen and the shed roof to their feet. Light wind; a short shot at preview settings.
version: 2
name: courtyard
seed: 20231104
frames: {start: 1001, end: 1036, fps: 24}
leaves:
  count: 20000
  species:
    - {name: maple, weight: 0.6, size_m: [0.09, 0.11], mass_per_area_gsm: 65, colours: ["#c4471b", "#e0921f", "#9c2a14", "#d8b02a"]}
    - {name: oak, weight: 0.4, size_m: [0.07, 0.10], mass_per_area_gsm: 90, colours: ["#8a5a22", "#a8742c", "#6e4a1c"]}
  wind_susceptibility: {min: 0.4, max: 0.9}
emitters:
  # the tree behind the props: 25 % of its leaves fall during the pre-roll and the shot
  - {name: maple_tree, from_mesh: {file: assets/maple.ply, translate: [1.0, 0.0, -5.5]}, species: [maple],
     release: {start_s: -12.0, end_s: 1.5, fraction: 0.25}}
  # out of frame above the props: the leaves that lie on them by the first frame, and a few still falling
  - {name: over_props, center: [0.0, 5.5, -1.0], radii: [5.5, 0.6, 3.0], trunk: false, weight: 1.0,
     release: {start_s: -12.0, end_s: -6.0}}
wind: {strength: 0.3, base_speed_mps: 0.3, direction: [1.0, 0.0, 0.2]}
ground:
  height: -0.4
  size_m: 30.0
  colour: "#6b6a5e"
  heightmap: {file: assets/courtyard_ground.png, size_m: 30.0, height_m: 0.4}
set:
  - {name: bench, file: assets/courtyard_bench.obj, translate: [-0.6, 0.0, 1.0], colour: "#6a4a2e"}
  - {name: car, file: assets/courtyard_car.obj, translate: [3.0, 0.0, -1.2], colour: "#3a4f6e"}
  - {name: steps, file: assets/courtyard_steps.obj, translate: [-2.6, 0.0, -1.5], colour: "#9a968c"}
  - {name: shed, file: assets/courtyard_shed.obj, translate: [-1.2, 0.0, -4.8], colour: "#7d5b45"}
camera: {position: [0.2, 2.8, 6.8], target: [0.2, 0.5, -1.6], focal_length_mm: 26.0, f_stop: 5.6,
         focus_distance_m: 8.5}
lighting: {type: sunsky, sun_elevation_deg: 50.0, sun_azimuth_deg: 240.0, turbidity: 3.0}
simulation: {preroll_s: 12.0}
collision: {rest_slope_deg: 35.0, friction: 0.3}
render:
  resolution: [480, 270]
  spp: 8
  max_depth: 5
  motion_blur: {shutter_deg: 180, samples: 3}
outputs:
  exr: {path: "renders/{shot}/{shot}.####.exr"}
  usd: {dir: "cache/{shot}"}
  preview: {exposure_ev: 1.5, view: aces}
