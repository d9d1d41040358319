"""Anny's phenotype shape parameters, import-free so that Blender can build its sliders even
when torch or anny are missing (the operator then reports how to install them)."""

# name -> (default, one-line description for tooltips)
ANNY_PHENOTYPES: dict[str, tuple[float, str]] = {
    "gender": (0.5, "0 female, 1 male"),
    "age": (0.5, "0 newborn, 0.5 young adult, 1 old"),
    "muscle": (0.5, "Muscle tone"),
    "weight": (0.5, "Body mass"),
    "height": (0.5, "Stature"),
    "proportions": (0.5, "Body proportions, from unusual to idealised"),
}
