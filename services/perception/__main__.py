from services.common.runner import run
from services.perception.api_router import make_app

run("perception", make_app)
