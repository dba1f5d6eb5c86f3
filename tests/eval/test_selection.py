import numpy as np

from unveiler import FactorisedPolicy, make_executor, make_selector
from unveiler.core.types import Outcome, Selection
from unveiler.eval.selection import density_of, markdown, selection_accuracy
from unveiler.synthetic import observe, random_scene
from unveiler.training.data import Demonstration
from unveiler.training.demonstrations import pack_step


class First:
    def select(self, obs):
        probs = np.zeros(obs.n_objects)
        probs[0] = 1.0
        return Selection(probs, 0)


def demos():
    policy = FactorisedPolicy(make_selector("heuristic"), make_executor("analytic"))
    out = []
    for seed, n in enumerate((4, 7, 10, 11)):
        obs = observe(*random_scene(np.random.default_rng(seed), n))
        decision = policy.act(obs)
        p = pack_step(obs, decision, [0], Outcome.OBSTACLE_REMOVED, 0)
        out.append(
            Demonstration(
                p["heightmap"],
                p["masks"],
                p["target_reference"],
                p["target_prior_px"],
                obs.target_index,
                int(p["label"]),
                p["teacher_probs"],
                p["acceptable"],
                p["grasp_pixel"],
                int(p["grasp_bin"]),
                float(p["grasp_aperture"]),
                "obstacle_removed",
                seed,
                0,
            )
        )
    return out


def test_agreement_with_teacher_and_oracle_by_group():
    data = demos()
    levels = {0: "partial", 1: "partial", 2: "full", 3: "full"}
    results = selection_accuracy({"heuristic": make_selector("heuristic"), "first": First()}, data, levels)
    assert results["heuristic"]["all"]["top1_teacher"] == 1.0  # the teacher agrees with itself
    assert results["first"]["all"]["top1_oracle"] == 1.0  # the acceptable set is {0} here
    assert results["first"]["9-20/full"]["n"] == 2 and results["first"]["1-5/partial"]["n"] == 1
    assert density_of(4) == "1-5" and density_of(8) == "6-8" and density_of(12) == "9-20"
    assert "| all | 4 |" in markdown(results)
