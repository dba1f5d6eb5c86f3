"""Plan the next removal from a labelled RGB-D scene folder, as another stack would call Unveiler.

    python examples/plan_from_rgbd.py examples/scenes/case-2000050000

The folder holds what a real camera gives (depth.png in millimetres, color.png, the intrinsics
and pose in scene.json) and the target's reference and rough location; see
unveiler/perception/scenes.py for the format and `unveiler export-scenes` for making more.
"""

import argparse

from unveiler.perception.scenes import load_scene
from unveiler.planner import RGBDPlanner


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scene", help="a scene folder (with scene.json)")
    parser.add_argument("--selector", default=None, help="with --executor: that pair, deciding sequentially (default: the default planner)")
    parser.add_argument("--executor", default=None)
    parser.add_argument("--policy", default=None, help="a policy label instead, e.g. 'sre+fcn[weights=fcn-compact-outcomes.safetensors]+joint[top_k=3]'")
    args = parser.parse_args()

    scene = load_scene(args.scene)
    planner = RGBDPlanner(args.selector, args.executor, workspace=scene.workspace, policy=args.policy)
    removal = planner.plan(
        scene.depth,
        scene.intrinsics,
        scene.camera_pose,
        scene.reference,
        prior_world=tuple(scene.prior_world),
        color=scene.color,
        depth_units=scene.depth_units,
    )
    obs = removal.observation
    print(f"{obs.n_objects} objects segmented; target {'object ' + str(obs.target_index) if obs.target_visible else 'not visible'}")
    print(f"remove object {removal.index} ({int(removal.mask.sum())} cells){' = the target' if removal.is_target else ''}")
    if removal.grasp is None:
        print("no push-grasp found for any object")
    else:
        g = removal.grasp
        print(f"push-grasp at ({g.position[0]:+.3f}, {g.position[1]:+.3f}) m, angle {g.angle:.3f} rad, aperture {g.aperture:.3f} m")
    timings = removal.decision.timings
    print(f"selector {1000 * timings.selector_s:.1f} ms, executor {1000 * timings.executor_s:.1f} ms")


if __name__ == "__main__":
    main()
