"""Stage 4 of the paper: ground plane, contact projection, support; MuJoCo verification.

- :mod:`ovow.physics.assemble`: :func:`~ovow.physics.assemble.assemble` (``ovow assemble``)
- :mod:`ovow.physics.ground`: ground candidates, scoring, alignment to z = 0
- :mod:`ovow.physics.contact`: contact projection and inter-object support per frame
- :mod:`ovow.physics.verify`: :func:`~ovow.physics.verify.verify` (``ovow verify``)
- :mod:`ovow.physics.config`: :class:`~ovow.physics.config.AssemblyConfig`, :class:`~ovow.physics.config.VerifyConfig`
"""
