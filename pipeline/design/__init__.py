"""Controller design: the source's PI tuning, RST pole placement, LQR on the shank model."""

from pipeline.design.lqr import LqrDesign, design_lqr, shank_state_space
from pipeline.design.pi import PiDesign, PiRow, design_pi
from pipeline.design.recommend import PiCandidate, PiRecommendation, recommend_pi
from pipeline.design.rst import RstDesign, design_rst, p_from_specs, poly_from_poles

__all__ = ["PiDesign", "PiRow", "design_pi", "RstDesign", "design_rst", "p_from_specs",
           "poly_from_poles", "LqrDesign", "design_lqr", "shank_state_space", "PiCandidate",
           "PiRecommendation", "recommend_pi"]
