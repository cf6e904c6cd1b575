"""ddhcd_rt.runtime"""
