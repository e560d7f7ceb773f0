std_msgs/Header header          # stamp: when the four distances were read; frame_id: the probe frame
float64[4] distances            # A-SEE laser i along its beam [m]; NaN: no reading (out of range, dropout)
