# Built-in simulated scene: a forward-facing capture, made for `--format llff`.
# What a real LLFF scene has and the object-centric scenes do not: content spread in depth
# (objects from about 2.5 to 6 units in front of the cameras) and a far background (a textured
# backdrop about 40 units away, filling every view), so the far/near depth ratio is about 16.
# A world-space grid must then span a box some 40 units deep for objects a unit across; NDC
# maps the backdrop to z near 1 and spends the depth resolution on the near content.
# The cameras look along -x at elevation 10 degrees (the forward-facing rig puts them on a
# disc around the point `radius` from the target); seen from the spherical band of the Blender
# and NSVF rigs the backdrop would hide the objects from behind, so this scene is for LLFF.
# For LLFF the views are train + val + test in one sequence (the loader splits them).
# The `simulator` block follows the schema in moenerf/data/simulate/spec.py.
name: forward
kind: simulated
simulator:
  supersample: 3
  cameras:
    train: 40
    val: 0
    test: 8
    resolution: [96, 72]
    camera_angle_x: 0.6911112070083618
    radius: 4.0
    elevation: [10.0, 10.0]
  lights:
    ambient: 0.35
    directional:
      - {direction: [1.0, -1.0, 2.0], intensity: 0.6}
      - {direction: [1.0, 0.8, 0.3], intensity: 0.25}
  materials:
    backdrop:
      albedo:
        color: [0.80, 0.76, 0.66]
        texture: {kind: noise, frequency: 0.12, octaves: 2, color: [0.35, 0.50, 0.62], seed: 11}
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
    moss:
      albedo:
        color: [0.35, 0.55, 0.30]
        texture: {kind: dots, frequency: 3.0, color: [0.85, 0.85, 0.55], radius: 0.3}
  objects:
    # the backdrop: a disc facing the cameras (normal along the rig's axis), 40 units from them
    - {name: backdrop, shape: disc, radius: 26.0, material: backdrop, position: [-35.45, 0.0, -6.25],
       rotation: [0.0, 80.0, 0.0]}
    - {name: ball, shape: sphere, radius: 0.25, material: clay, position: [1.35, -0.40, 0.30]}
    - {name: ring, shape: torus, major_radius: 0.28, minor_radius: 0.08, material: stripes,
       position: [0.70, 0.45, 0.65], rotation: [60.0, 0.0, 30.0]}
    - {name: crate, shape: box, size: [0.55, 0.55, 0.55], rounding: 0.05, material: checker,
       position: [0.0, 0.55, -0.35], rotation: [0.0, 0.0, 25.0]}
    - {name: capsule, shape: capsule, radius: 0.22, height: 0.8, material: moss,
       position: [-1.0, -1.05, -0.60], rotation: [20.0, 0.0, 0.0]}
    - {name: pillar, shape: cylinder, radius: 0.30, height: 2.2, material: clay,
       position: [-2.2, 1.6, 0.2]}
