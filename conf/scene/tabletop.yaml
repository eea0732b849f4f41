# Built-in simulated scene "tabletop".  Its spec ships with the package
# (moenerf/data/simulate/scenes/tabletop.yaml, described there) and is selected here by name,
# so an installed moenerf and this config read the same file.
name: tabletop
kind: simulated
simulator: ${moenerf_scene:tabletop}
