"""Users' own captures -> posed, metric scenes: `msapr map` (structure from motion with
pycolmap, the optional extra ``msapr[map]``).

A capture is a folder of walks (photo folders or videos) per scene
(:mod:`~msapr.mapping.capture`); :func:`~msapr.mapping.run.map_capture` turns it into a
folder that `msapr pack` reads as one dataset (format ``map``), with the test split chosen at
map time and the coverage of the test walks reported before any training.
"""
