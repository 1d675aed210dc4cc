"""cogrobot: a bimanual robot policy from text-to-video diffusion through optical flow.

The library is layered; a module imports only from layers below its own (checked by ``lint-imports``,
see docs/architecture.md), top to bottom: ``cli``/``testing`` -> ``experiment`` -> ``control`` ->
``plugins`` -> ``policy`` -> ``train`` -> ``sim``/``teleop`` -> ``data``/``models``/``kinematics``/
``eval`` -> ``rundir`` -> ``assembler`` -> ``config``/``media`` -> ``registry``/``checkpoint``/
``hookspecs`` -> ``io``/``nn`` -> ``core``.
"""

__version__ = "0.1.0"
