from tests.service_fixtures import db_url, make_services, redis_url  # noqa: F401
