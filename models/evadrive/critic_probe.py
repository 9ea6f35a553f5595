"""`python -m evadrive.critic_probe`: the critic probe (evadrive.train.critic_probe)."""
from evadrive.train.critic_probe import main

if __name__ == "__main__":
    main()
