"""Files that ship with the package (the gripper URDF; later, model weights)."""
