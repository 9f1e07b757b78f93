"""`dlo trial`: the paper's real-robot experiment (Table III) rehearsed end to end on the simulated cell.

camera -> perception -> policy -> bridge -> arm -> rope, one module per step of the data flow:
``cell`` (the cell: the paper's seven DLOs, the scenes, the estimation frame the camera sees),
``run`` (one trial's stages, each of which may refuse with a named reason), ``grid`` (the paper's
grid of DLOs x ring angles, Table III beside the paper's, the contact sheet).

Imports sim, models, workbench.perception, workbench.bridge (its client and the sim/franka
bridge process) and workbench.app.robot's GUI-free conversions of a primitive to a bridge plan.
"""
