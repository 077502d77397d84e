"""The font lookup the drive window, the speedometer and the questionnaires share."""

from __future__ import annotations

__all__ = ["font"]


def font(size: int, cache: dict):
    """pygame's default font at ``size`` px, kept in ``cache`` (the caller's: a font is valid
    only within the ``pygame.font`` session that made it, and a window's objects live in
    one session), initialising ``pygame.font`` if needed."""
    import pygame

    if size not in cache:
        if not pygame.font.get_init():
            pygame.font.init()
        cache[size] = pygame.font.Font(None, size)
    return cache[size]
