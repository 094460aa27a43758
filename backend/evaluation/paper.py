"""The Ex-PerAct paper's Table 1 (Zheng, Zhou, Chen) and the names of its rows."""

ROW_NAMES = {
    "image_bc": "Image BC (CNN)",
    "obs_only": "Obs only",
    "obs_skill": "Obs + skill",
    "obs_lang": "Obs + lang (FiLM)",
    "peract": "PerAct (late fusion)",
    "single_lang": "Ex-PerAct single lang",
    "multi_lang": "Ex-PerAct multi lang",
}
# Success %, 10 demos and 25 episodes per task, the tasks in PAPER_TASKS' order, then the mean. No Image-BC row.
PAPER_TABLE1 = {
    "obs_only": [20, 40, 8, 36, 16, 0, 0, 60, 22.5],
    "obs_skill": [28, 56, 16, 48, 16, 4, 20, 72, 32.5],
    "obs_lang": [64, 68, 32, 60, 28, 8, 28, 56, 43.0],
    # The paper's "Obs + lang" row is PerAct itself: our FiLM variant (obs_lang) and PerAct's own
    # late fusion (peract) both stand beside it.
    "peract": [64, 68, 32, 60, 28, 8, 28, 56, 43.0],
    "single_lang": [76, 80, 44, 60, 32, 0, 36, 92, 52.5],
    "multi_lang": [72, 80, 44, 88, 40, 8, 24, 88, 55.5],
}
PAPER_TASKS = (
    "open_drawer",
    "meat_off_grill",
    "slide_block_to_color_target",
    "turn_tap",
    "close_jar",
    "stack_blocks",
    "light_bulb_in",
    "push_buttons",
)
