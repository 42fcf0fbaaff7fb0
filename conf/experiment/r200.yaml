# The default experiment's own settings without the recipe conf/config.yaml adds to it for
# BCDDPG and DDPG on the flocking task (conf/recipe/): the main job before the recipe became
# its default, behind results/train_r200/ and the docs' commands that name it.
defaults:
  - default
  - _self_
