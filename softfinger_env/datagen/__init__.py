"""Data and media jobs on the simulated finger: perception datasets (`collect`), simulated
recordings in a real rig's format (`recording`), the contact sheet (`contact_sheet`) and
the shipped model files (`model_files`). They use the simulation and `perception`'s
dataset format; nothing here knows the Gymnasium tasks."""
