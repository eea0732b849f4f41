# Built-in simulated scene "translucent".  Its spec ships with the package
# (moenerf/data/simulate/scenes/translucent.yaml, described there) and is selected here by name,
# so an installed moenerf and this config read the same file.
name: translucent
kind: simulated
simulator: ${moenerf_scene:translucent}
