"""Datasets: MuJoCo collection into LeRobot v3, training windows over any LeRobot dataset, MCAP in and out.

Modules (imported on use, so a data-loader worker does not pay for lerobot or mcap):
  collect       `ghvae collect`: episodes in worker processes -> a LeRobot dataset (create or append)
  policies      the scripted explore / goal policies
  windows       `WindowDataset`: context + horizon windows, decoded-frame cache, action statistics
  tasks         planning tasks (start state, goal image, goal positions) from goal episodes
  mcap_read     an MCAP file's topics, metadata and decoded messages (ROS 2, protobuf, JSON)
  mcap_messages decoded messages -> images and vectors
  mcap_write    `EpisodeMcapWriter` / `write_episode_mcap`: episodes as Foxglove messages
  mcap_export   `ghvae export-mcap`: dataset episodes -> one MCAP file
  mcap_align    MCAP recordings -> episodes, frames and actions aligned by log time
  mcap_import   `ghvae import-mcap`: ROS 2 / Foxglove image and action topics -> a LeRobot dataset
  lerobot_io    reading the LeRobot v3 layout with pyarrow at full precision
"""
