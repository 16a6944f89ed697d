"""Personalization of the universal prior to one phone scan (URAvatar Sec. 3.3): the phone
subject as prior samples (phone_data) and the environment's light fit (light_fit)."""
