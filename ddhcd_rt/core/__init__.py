"""ddhcd_rt.core"""
