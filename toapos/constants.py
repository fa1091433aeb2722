"""Physical and system constants, defined once (DESIGN.md 6; SPEC.md 0 and 2.4)."""

#: Speed of light in vacuum [m/s].  Field logs convert timing values with this exact value
#: (DESIGN.md 4).  The thesis rounds to 3e8 (SPEC.md 0); use ``C_THESIS`` to reproduce it.
SPEED_OF_LIGHT = 299_792_458.0

#: The thesis's rounded speed of light [m/s] (SPEC.md 0).
C_THESIS = 3.0e8

#: LTE basic time unit T_s = 1 / (15000 * 2048) s ~ 32.55 ns (SPEC.md 2.4).
LTE_TS = 1.0 / (15000.0 * 2048.0)

#: Timing-advance correction step, 16 T_s [s] (SPEC.md 2.4).
LTE_TA_STEP = 16.0 * LTE_TS
