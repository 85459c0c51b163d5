# All agents of a scenario (recorded at the start of a bag, may repeat).

# stamp = time the list was published or recorded; frame_id unused (empty).
std_msgs/Header header

# One entry per agent.
AgentInfo[] agents
