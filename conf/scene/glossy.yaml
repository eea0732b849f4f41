# Built-in simulated scene "glossy".  Its spec ships with the package
# (moenerf/data/simulate/scenes/glossy.yaml, described there) and is selected here by name,
# so an installed moenerf and this config read the same file.
name: glossy
kind: simulated
simulator: ${moenerf_scene:glossy}
