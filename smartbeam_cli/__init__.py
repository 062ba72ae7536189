"""smartbeam: active vibration control of piezo-actuated smart structures.

The library is organised one module per block of the loop: :mod:`.plant`,
:mod:`.sensors`, :mod:`.fusion`, :mod:`.observers`, :mod:`.controllers`,
:mod:`.excitation`, :mod:`.metrics`, composed by :mod:`.engine`. The scenario
layer (:mod:`.scenario`) turns a YAML file into those blocks; the CLI
(:mod:`.cli`) is a thin shell around both.
"""

__version__ = "0.1.0"
