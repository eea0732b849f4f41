# Built-in simulated scene: glossy (Blinn-Phong specular) objects, some textured,
# beside matte ones.  Highlights move with the view; the ground stays matte.
name: glossy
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
    ambient: 0.3
    directional:
      - {direction: [1.0, -1.0, 2.0], intensity: 0.55}
      - {direction: [-1.0, 0.8, 0.5], intensity: 0.2}
  materials:
    ground:
      albedo:
        color: [0.70, 0.70, 0.66]
        texture: {kind: noise, frequency: 1.5, color: [0.58, 0.55, 0.62], seed: 11}
    red_gloss:
      albedo: {color: [0.70, 0.12, 0.10]}
      specular: {strength: 0.5, shininess: 30.0}
    gold_dots:
      albedo:
        color: [0.75, 0.58, 0.20]
        texture: {kind: dots, frequency: 4.0, color: [0.25, 0.15, 0.05], radius: 0.3, softness: 0.15}
      specular: {strength: 0.45, shininess: 50.0, color: [1.0, 0.9, 0.7]}
    blue_checker_gloss:
      albedo:
        color: [0.20, 0.30, 0.65]
        texture: {kind: checker, frequency: 3.5, color: [0.80, 0.82, 0.85], softness: 0.12}
      specular: {strength: 0.35, shininess: 25.0}
    matte_stripes:
      albedo:
        color: [0.35, 0.60, 0.35]
        texture: {kind: stripes, frequency: 5.0, color: [0.90, 0.88, 0.80], softness: 0.15}
  objects:
    - {name: ground, shape: disc, radius: 1.0, material: ground, position: [0.0, 0.0, -0.6]}
    - {name: red_ball, shape: sphere, radius: 0.38, material: red_gloss, position: [-0.40, -0.30, -0.22]}
    - {name: gold_ball, shape: sphere, radius: 0.30, material: gold_dots, position: [0.40, 0.35, -0.30]}
    - {name: ring, shape: torus, major_radius: 0.32, minor_radius: 0.11, material: blue_checker_gloss,
       position: [0.35, -0.40, -0.15], rotation: [70.0, 0.0, -30.0]}
    - {name: pillar, shape: capsule, radius: 0.16, height: 0.55, material: matte_stripes,
       position: [-0.30, 0.45, -0.16]}
