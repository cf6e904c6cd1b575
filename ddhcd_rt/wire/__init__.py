"""ddhcd_rt.wire"""
