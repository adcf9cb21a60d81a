from services.common.runner import run
from services.policy.api_router import make_app

run("policy", make_app)
