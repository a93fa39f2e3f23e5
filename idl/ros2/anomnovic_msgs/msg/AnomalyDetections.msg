# Everything AnomNOVIC-RT found in one camera frame, with per-stage times.
# Must stay field-for-field equal to idl/anomnovic_msgs/msg/AnomalyDetections.idl.
# DDS: topic rt/anomnovic/detections, type anomnovic_msgs::msg::dds_::AnomalyDetections_.

# Stamp and frame_id of the source image.
std_msgs/Header header
# Source image size in pixels.
uint32 image_width
uint32 image_height
# Detections, best score first.
AnomalyDetection[] detections
# Per-stage wall times of this frame in milliseconds.
float32 preprocess_ms
float32 mae_ms
float32 localize_ms
float32 crops_ms
float32 classify_ms
# Frame received -> detections written.
float32 total_ms
