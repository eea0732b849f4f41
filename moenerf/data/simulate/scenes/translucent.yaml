# Built-in simulated scene: a semi-transparent shell around opaque textured
# objects.  Rays cross the shell's front and back faces (each a thin shell of
# constant density) and reach the objects inside or the background.
name: translucent
kind: simulated
simulator:
  supersample: 3
  max_layers: 8
  cameras:
    train: 100
    val: 20
    test: 50
    resolution: [100, 100]
    camera_angle_x: 0.6911112070083618
    radius: 4.0
    elevation: [10.0, 75.0]
  lights:
    ambient: 0.4
    directional:
      - {direction: [1.0, -1.0, 2.0], intensity: 0.55}
      - {direction: [-1.0, 0.6, 0.4], intensity: 0.2}
  materials:
    ground:
      albedo:
        color: [0.70, 0.68, 0.62]
        texture: {kind: noise, frequency: 1.5, color: [0.52, 0.58, 0.56], seed: 5}
    glass:
      albedo: {color: [0.55, 0.80, 0.95]}
      transparency: {opacity: 0.25}
    checker:
      albedo:
        color: [0.90, 0.85, 0.75]
        texture: {kind: checker, frequency: 4.0, color: [0.80, 0.35, 0.10], softness: 0.12}
    stripes:
      albedo:
        color: [0.25, 0.55, 0.30]
        texture: {kind: stripes, frequency: 5.0, color: [0.95, 0.85, 0.40], softness: 0.15, axis: [0.0, 0.0, 1.0]}
  objects:
    - {name: ground, shape: disc, radius: 1.0, material: ground, position: [0.0, 0.0, -0.85]}
    - {name: shell, shape: sphere, radius: 0.78, material: glass, position: [0.0, 0.0, -0.05]}
    - {name: core, shape: box, size: [0.55, 0.55, 0.55], rounding: 0.06, material: checker,
       position: [0.0, 0.0, -0.12], rotation: [20.0, 30.0, 10.0]}
    - {name: post, shape: cylinder, radius: 0.09, height: 0.7, material: stripes,
       position: [0.42, 0.20, -0.20], rotation: [0.0, 15.0, 0.0]}
