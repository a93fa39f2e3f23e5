# One anomaly on the known table, named by NOVIC.
# Must stay field-for-field equal to idl/anomnovic_msgs/msg/AnomalyDetection.idl.

# Box in pixels of the source image (center.theta = 0).
vision_msgs/BoundingBox2D bbox
# NOVIC's best noun for the crop.
string noun
# Sum of the noun's token log-probabilities under the NOVIC decoder (<= 0).
float32 novic_log_prob
# MAE anomaly confidence of the box, in [0, 1].
float32 anomaly_score
# Combined score: exp(s_p * novic_log_prob) * anomaly_score.
float32 score
