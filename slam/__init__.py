"""Transport-free forest SLAM: message decoding, deskewing, ICP front end, GTSAM back end."""
