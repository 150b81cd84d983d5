"""Viewers: episodes as rerun recordings and as viser 3-D scenes, and headless screenshots.

rerun_log   an episode as a rerun .rrd (no viewer needed to write it)
viser_app   the MuJoCo scene of an episode in viser: live server (127.0.0.1) or an HTML page
chain       an evaluated chain as a rerun recording
screenshot  headless Chromium screenshots of the viewers' pages
"""
