"""Safety of the person being stimulated: the stimulation guard and (to come) the supervisor."""
