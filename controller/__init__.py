"""mrhil controller: the real-time variable-feedback semi-active damper controller.

It talks to the world only through ``bridge`` and never imports ``plant_sim``.
"""
