# python -m experiments.train_policy task=pull_drawer|peg_in_hole|put_ball|open_bottle
#   tactile=none|direct|byol|tpp [encoder_checkpoint=RUN_DIR] [policy.tactile.features=F]
#   [policy.tactile.readout=R] [run_dir=D] [trainer.max_steps=N]
# python -m experiments.train_policy dataset=PATH.zarr[.zip] tactile=... (a recorded dataset)
# Schema: exumi_jax/policy/config.py::PolicyTrainConfig (unknown keys are errors);
# policy.* is exumi_jax/models/policy.py::PolicyConfig (ViT, denoiser, DDIM steps), policy_data.* the
# samples (exumi_jax/data/policy_samples.py::PolicyDataConfig), trainer.* the optimizer and
# loop (exumi_jax/engine/config.py::TrainerConfig; policy defaults in the schema), env.* the
# renderer used when demonstrations are collected (exumi_jax/sim/tasks/base.py::TaskConfig).
# demos: a store from experiments.collect_demos (default data/demos_<task>.zarr, collected when
# missing with demos_episodes=150); max_demos=N trains on its first N episodes only.
# dataset: instead of task + demos, any dataset of the store's schema (ours, UMI / exUMI
# .zarr or .zarr.zip); task is then a label (default: the file name), env is not read, there is
# no closed-loop evaluation; camera0_rgb is resized to policy.image_size and tactile_combined to
# the frozen encoder's resolution or policy_data.tactile_resolution (0 = as stored), with
# cv2.INTER_AREA. A key the inputs read that the dataset lacks is an error naming it.
# policy_data (dataset= runs): obs_down_sample_steps=k (observation steps k frames apart);
# latency.camera_s|tactile_s|robot_s|gripper_s|action_s: the deployed rig's latencies, which the
# deployment loop corrects for (s; null = measured with the dataset, else 0; the run's
# config.json and its export hold the resolved numbers); shift.* (same keys, default 0): shifts
# applied to the samples, for a dataset whose streams are not on one clock (UMI latency_steps).
# tactile=tpp|byol: the frozen encoder of a pretraining run (experiments.pretrain), whose
# tactile resolution must equal the demonstrations' (env.tactile_resolution, default 32).
# policy.tactile.features: what it gives (tpp: vae_latent | fusion_tokens | pooled; byol:
# feature_map | pooled; default the first), policy.tactile.readout: how a feature map is read
# (keypoints | attention | mean; exumi_jax/models/readout.py::TactileConfig);
# encoder_random_init=true: the same architecture freshly initialised (the control arm).
# run_dir default: runs/policy_<task>_<tactile>. Re-running resumes (as experiments.pretrain).
defaults:
  - train_policy_schema
  - wandb: offline
  - common/entry_point
  - _self_
