"""The simulator: MetaWorld tasks with two camera views, their language, and the evaluation scenes.

tasks         task names, suites (MT10, MT50), difficulty groups
language      canonical instructions, training paraphrases and held-out phrasings
embodiment    the robot as a policy sees it (state and action names), cameras: no MuJoCo import
variations    MetaWorld's 50 placements per task, fixed once, and the train / held-out split
scenes        the held-out evaluation scenes, drawn seeded and checked disjoint from training
scene_check   trivla-min scenes: report the scenes, check the scripted expert solves them
env           MetaWorldEnv: proprioceptive state + two rendered views, privileged state kept apart
chain_layout  the chain scene's fixtures, slots, labels and thresholds, as data
chain_scene   one MuJoCo scene with five fixtures, for CALVIN-style chains
chain_tasks   the chain set's subtasks, preconditions, instructions and experts
"""
