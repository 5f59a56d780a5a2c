"""Potential-based reward shaping: the wrapper and the potentials (UPSA's AMDP, MRL's online tiles).

LPSA's latent shaping (:mod:`abshape_cli.shaping.latent`) needs torch and is imported from there.
"""

from abshape_cli.shaping.amdp_potential import AMDPPotential
from abshape_cli.shaping.mrl import MRLPotential
from abshape_cli.shaping.wrapper import Potential, PotentialShaping

__all__ = ["AMDPPotential", "MRLPotential", "Potential", "PotentialShaping"]
