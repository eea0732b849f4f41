# Built-in simulated scene "diffuse".  Its spec ships with the package
# (moenerf/data/simulate/scenes/diffuse.yaml, described there) and is selected here by name,
# so an installed moenerf and this config read the same file.
name: diffuse
kind: simulated
simulator: ${moenerf_scene:diffuse}
