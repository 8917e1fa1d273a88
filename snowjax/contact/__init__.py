"""Contact laws, one per module: normal spring, dashpots, Coulomb shear spring, parallel bond."""

from .bond import BondGeometry, bond_geometry, bond_increment, bond_stresses
from .damping import dashpot_coefficient, reduced_mass
from .normal import normal_spring_force, normal_stiffness
from .tangential import coulomb_shear, shear_stiffness

__all__ = [
    "BondGeometry", "bond_geometry", "bond_increment", "bond_stresses",
    "dashpot_coefficient", "reduced_mass", "normal_spring_force", "normal_stiffness",
    "coulomb_shear", "shear_stiffness",
]
