"""ddhcd_rt.control"""
