"""Physical and system constants, defined once [N-1]."""

#: Speed of light in vacuum [m/s].  Field logs convert timing values with this exact value
#: (docs/field-logs.md).  The thesis rounds to 3e8 [N-1]; use ``C_THESIS`` to reproduce it.
SPEED_OF_LIGHT = 299_792_458.0

#: The thesis's rounded speed of light [m/s] (thesis Ch. 2).
C_THESIS = 3.0e8

#: LTE basic time unit T_s = 1 / (15000 * 2048) s ~ 32.55 ns ([N-1]).
LTE_TS = 1.0 / (15000.0 * 2048.0)

#: Timing-advance correction step, 16 T_s [s] (thesis Sec. 2.1.1, Fig. 2.2).
LTE_TA_STEP = 16.0 * LTE_TS
