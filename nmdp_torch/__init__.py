"""nmdp_torch: policy gradients for Noise-Action MDPs (Dvijotham & Todorov).

Layers, each importing only the ones before it:

    problems  ->  exact  ->  policies  ->  rollouts  ->  critics  ->  gradients  ->  trainers

``train.py`` and ``evaluate.py`` at the repository root are the two entry points.
"""

__version__ = "0.1.0"
