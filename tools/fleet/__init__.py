"""Fleet analysis: many vehicles' logs analysed in parallel, and each vehicle's trend over its life."""
