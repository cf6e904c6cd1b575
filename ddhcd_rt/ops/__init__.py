"""ddhcd_rt.ops"""
