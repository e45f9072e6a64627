"""Physical constants shared by the simulator and the agent, each defined once (SI units)."""

# Standard gravity (m/s^2, CGPM 1901). A site's local g differs by up to about 0.3 %; the
# simulator and the agent use the same value, so their force-to-mass conversions agree.
GRAVITY_M_S2 = 9.80665
