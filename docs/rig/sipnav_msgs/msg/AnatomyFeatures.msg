std_msgs/Header header          # stamp: the frame's acquisition time
string[] classes                # anatomy class per feature ("pl", "rs", ...)
geometry_msgs/Point[] points    # p: matched feature, probe frame [m]
geometry_msgs/Point[] targets   # p*: template feature, probe frame [m]
string error                    # why the frame gave no features ("" when it did)
