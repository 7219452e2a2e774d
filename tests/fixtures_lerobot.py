"""Options of a LeRobot Diffusion Policy small enough for two CPU optimisation steps in a test."""

TINY_LEROBOT_ARGS = {"policy.down_dims": [32, 64], "policy.diffusion_step_embed_dim": 32,
                     "policy.spatial_softmax_num_keypoints": 8, "policy.horizon": 8,
                     "policy.n_action_steps": 4, "policy.drop_n_last_frames": 3,
                     "policy.num_inference_steps": 3}
