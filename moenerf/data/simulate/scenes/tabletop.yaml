# Built-in simulated scene: a table-top arrangement, flat and wide -- the content is about
# 2.7 x 1.9 x 0.45 world units, six times wider than it is tall -- so a cube box around it
# leaves most voxels empty (the scene the tight scene box, docs/core.md "Scene box", is
# measured on).  Wood, paper and fruit are matte; only the glazed plate, the enamel mug
# and the metal tin are specular (Blinn-Phong), as their materials call for.  No
# transparency: nothing here needs it.
name: tabletop
kind: simulated
simulator:
  supersample: 3
  cameras:
    train: 100
    val: 20
    test: 50
    resolution: [100, 100]
    camera_angle_x: 0.6911112070083618
    radius: 4.0
    elevation: [20.0, 80.0]
    target: [0.0, 0.0, -0.1]
  lights:
    ambient: 0.35
    directional:
      - {direction: [1.0, -1.0, 2.0], intensity: 0.55}
      - {direction: [-1.0, 0.7, 0.6], intensity: 0.2}
  materials:
    wood:
      albedo:
        color: [0.62, 0.44, 0.28]
        texture: {kind: stripes, frequency: 6.0, color: [0.48, 0.32, 0.19], softness: 0.35, axis: [1.0, 0.15, 0.0]}
    glazed:
      albedo:
        color: [0.92, 0.92, 0.88]
        texture: {kind: dots, frequency: 9.0, color: [0.20, 0.35, 0.70], radius: 0.22, softness: 0.2}
      specular: {strength: 0.5, shininess: 60.0}
    enamel:
      albedo: {color: [0.75, 0.15, 0.12]}
      specular: {strength: 0.45, shininess: 40.0}
    tin:
      albedo: {color: [0.55, 0.57, 0.60]}
      specular: {strength: 0.6, shininess: 25.0, color: [1.0, 0.95, 0.85]}
    cover_blue:
      albedo:
        color: [0.18, 0.28, 0.55]
        texture: {kind: checker, frequency: 7.0, color: [0.85, 0.80, 0.65], softness: 0.15}
    cover_green:
      albedo:
        color: [0.25, 0.50, 0.30]
        texture: {kind: stripes, frequency: 8.0, color: [0.90, 0.85, 0.40], softness: 0.15, axis: [0.0, 1.0, 0.0]}
    apple:
      albedo:
        color: [0.80, 0.60, 0.10]
        texture: {kind: noise, frequency: 6.0, color: [0.55, 0.70, 0.15], seed: 4}
  objects:
    - {name: top, shape: box, size: [2.6, 1.8, 0.08], rounding: 0.02, material: wood, position: [0.0, 0.0, -0.24]}
    - {name: plate, shape: cylinder, radius: 0.34, height: 0.04, material: glazed, position: [-0.65, 0.25, -0.18]}
    - {name: apple1, shape: sphere, radius: 0.11, material: apple, position: [-0.70, 0.30, -0.05]}
    - {name: apple2, shape: sphere, radius: 0.10, material: apple, position: [-0.52, 0.12, -0.06]}
    - {name: mug, shape: cylinder, radius: 0.12, height: 0.26, material: enamel, position: [0.30, 0.50, -0.07]}
    - {name: handle, shape: torus, major_radius: 0.07, minor_radius: 0.022, material: enamel,
       position: [0.44, 0.50, -0.07], rotation: [90.0, 0.0, 0.0]}
    - {name: book1, shape: box, size: [0.62, 0.44, 0.07], rounding: 0.01, material: cover_blue,
       position: [0.70, -0.35, -0.165], rotation: [0.0, 0.0, 12.0]}
    - {name: book2, shape: box, size: [0.52, 0.38, 0.06], rounding: 0.01, material: cover_green,
       position: [0.68, -0.33, -0.10], rotation: [0.0, 0.0, -8.0]}
    - {name: tin, shape: cylinder, radius: 0.16, height: 0.12, material: tin, position: [-0.30, -0.50, -0.14]}
    - {name: ring, shape: torus, major_radius: 0.18, minor_radius: 0.035, material: enamel,
       position: [1.00, 0.45, -0.165]}
