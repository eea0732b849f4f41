# Built-in simulated scene: diffuse surfaces only (no specular, no transparency).
# Smooth low-frequency regions (a large softly mottled sphere, a ground disc)
# next to fine procedural textures (a checkered box, a striped torus).
# The `simulator` block follows the schema in moenerf/data/simulate/spec.py.
name: diffuse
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
    elevation: [10.0, 75.0]
  lights:
    ambient: 0.35
    directional:
      - {direction: [1.0, -1.0, 2.0], intensity: 0.6}
      - {direction: [-1.0, 0.6, 0.4], intensity: 0.2}
  materials:
    ground:
      albedo:
        color: [0.72, 0.68, 0.60]
        texture: {kind: noise, frequency: 1.5, color: [0.55, 0.60, 0.50], seed: 3}
    clay:
      albedo:
        color: [0.30, 0.45, 0.75]
        texture: {kind: noise, frequency: 2.0, color: [0.45, 0.60, 0.85], seed: 7}
    checker:
      albedo:
        color: [0.85, 0.80, 0.70]
        texture: {kind: checker, frequency: 4.0, color: [0.60, 0.15, 0.12], softness: 0.12}
    stripes:
      albedo:
        color: [0.90, 0.75, 0.25]
        texture: {kind: stripes, frequency: 5.0, color: [0.20, 0.35, 0.20], softness: 0.15, axis: [1.0, 0.0, 0.0]}
  objects:
    - {name: ground, shape: disc, radius: 1.0, material: ground, position: [0.0, 0.0, -0.6]}
    - {name: ball, shape: sphere, radius: 0.45, material: clay, position: [-0.35, 0.30, -0.15]}
    - {name: crate, shape: box, size: [0.55, 0.55, 0.55], rounding: 0.05, material: checker,
       position: [0.42, -0.25, -0.32], rotation: [0.0, 0.0, 25.0]}
    - {name: ring, shape: torus, major_radius: 0.30, minor_radius: 0.09, material: stripes,
       position: [0.35, 0.45, 0.05], rotation: [65.0, 0.0, 20.0]}
