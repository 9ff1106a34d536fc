"""Class colours shared by the 3D scene and the top-down map (matplotlib's tab10)."""

CLASS_COLOURS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
                 (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]


def class_colour(i: int) -> tuple[int, int, int]:
    """RGB (0-255) of class ``i``."""
    return CLASS_COLOURS[i % len(CLASS_COLOURS)]
